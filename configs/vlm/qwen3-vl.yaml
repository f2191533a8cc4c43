# Sampling for the Qwen3-VL family: the paper's generation table (appendix), used for Franka Kitchen
# with Qwen/Qwen3-VL-8B-Instruct. Any field can still be overridden (labeler.<field>=...).
match: [qwen3-vl, qwen3_vl]        # substrings of labeler.model (lower case) that select this file
sampling:
  temperature: 0.7
  top_p: 0.8
  top_k: 20
  repetition_penalty: 1.0
  presence_penalty: 1.5
  max_tokens: 16384                # "output sequence length"
