run:
  name: phi-quality.button-press.vlm-pbrs.seed-2
  method: vlm-pbrs
  steps: 30000
  seed: 2
  runs_dir: runs
  folder: runs/phi-quality/button-press/vlm-pbrs/seed-2
  device: auto
  checkpoint_every_steps: 5000
  follow_launcher: true
  launcher_grace_s: 5.0
  report_every_s: 5.0
zenoh:
  mode: client
  connect:
  - tcp/127.0.0.1:47935
  router_listen:
  - tcp/127.0.0.1:47935
  start_router: true
  multicast_scouting: false
  router_timeout_s: 30.0
  router_connect:
  - tcp/127.0.0.1:33177
  credentials: ''
  access_control: true
env:
  task: button-press
  image_size: 84
  shadows: false
  observation: paper
  goal: ''
  episode_steps: 0
  camera: ''
  obs_bound: 0.0
  id: ''
  entry_point: ''
  kwargs: {}
  success: ''
  truth: ''
  observation_dim: 0
  action_dim: 0
actors:
  count: 2
  chunk_steps: 50
  max_unacked_chunks: 2
  resend_after_s: 10.0
  torch_threads: 1
  envs_per_actor: 1
labeler:
  backend: oracle
  name: phi-quality-labeler
  external: true
  accuracy: 1.0
  order_bias: 0.0
  no_preference_rate: 0.0
  first_image_bias: 0.0
  profile: none
  stats: null
  order: single
  same_state_tol: 0.001
  seed: 2
  timeout_s: 900.0
  max_batch_pairs: 256
  delay_s: 0.0
  model: Qwen/Qwen3-VL-8B-Instruct
  prompt_template: auto
  cache_path: runs/labeler-cache.sqlite
  temperature: 0.7
  top_p: 0.8
  top_k: 20
  repetition_penalty: 1.0
  presence_penalty: 1.5
  max_tokens: 16384
  base_url: http://127.0.0.1:8000/v1
  api_key_env: OPENAI_API_KEY
  concurrency: 8
  request_timeout_s: 600.0
  retries: 3
  retry_backoff_s: 1.0
  png_compress_level: 0
  extended_sampling: true
  device: auto
  dtype: auto
  trust_remote_code: false
  generate_batch: 8
  max_model_len: 32768
  gpu_memory_utilization: 0.9
  tensor_parallel_size: 1
  image_placeholder: auto
potential:
  queries_per_round: 20
  label_every_steps: 1000
  query_budget: 20000
  lam: 0.9
  lr: 0.0003
  kernels:
  - 5
  - 3
  - 3
  - 3
  channels:
  - 16
  - 32
  - 64
  - 128
  strides:
  - 3
  - 2
  - 2
  - 2
  loss: ce
  schedule: sync
  model: cnn
  head: reference
  regimen: reference
  max_epochs: 10
  stop_accuracy: 0.97
  updates_per_round: 50
  batch_size: 64
  ensemble: 3
  augment_shift: 0
  loss_on: sigmoid
  standardize: false
  reservoir_size: 10000
  torch_threads: 1
  truth_scale:
  - 0.09300000000000001
  - 0.2852364795903495
sac:
  hidden: 256
  layers: 3
  actor_lr: 0.0003
  critic_lr: 0.0003
  alpha_lr: 0.0003
  batch_size: 256
  init_temperature: 0.1
  tau: 0.005
  target_update_every: 2
  gamma: 0.99
  replay_capacity: 100000
  initial_exploration_steps: 2000
  updates_per_step: 1.0
  policy_publish_every: 250
  relabel_batch: 512
  replay_storage: disk
  keep_replay: false
  matmul_precision: ieee
  torch_threads: 1
eval:
  every_steps: 2000
  episodes: 3
  final_wait_s: 300.0
