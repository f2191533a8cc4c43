# Sampling for the Ovis2 family (AIDC-AI/Ovis2-16B labels Meta-World in the paper, which gives no
# generation settings for it). These follow the Ovis2 model card's example code on Hugging Face
# (AIDC-AI/Ovis2-*, "gen_kwargs = dict(max_new_tokens=1024, do_sample=False, top_p=None, top_k=None,
# temperature=None, repetition_penalty=None, ...)"): greedy decoding, up to 1024 new tokens; the
# official runner (github AIDC-AI/Ovis, branch v2.0, ovis/serve/runner.py) is greedy too.
# The weights' generation_config.json holds sampling defaults instead (do_sample true, temperature
# 0.7, top_p 0.8, top_k 20, repetition_penalty 1.05): set those fields to use them.
# Ovis2 ships its own modelling code (trust_remote_code) and uses "<image>" as its image token.
match: [ovis2]
sampling:
  temperature: 0.0                 # greedy (do_sample=False)
  top_p: 1.0
  top_k: -1
  repetition_penalty: 1.0
  presence_penalty: 0.0
  max_tokens: 1024
  trust_remote_code: true
