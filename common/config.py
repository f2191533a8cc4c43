"""Run configuration: validated data, the paper's values as defaults.

Resolution order, later wins: the defaults below (the paper's values; each says which
table it comes from) → a profile from ``configs/<profile>.yaml`` (``cpu`` shrinks images,
buffer and budgets for a machine without a GPU) → ``--config FILE`` → ``key.path=value``
overrides from the command line. An invalid config raises ``ConfigError`` naming the
field and what is wrong, before anything starts.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Any, Literal

import yaml
from pydantic import BaseModel, ConfigDict, Field, ValidationError, field_validator, model_validator

from common.algo.methods import METHODS, Method, MethodName
from common.protocol import keys
from common.run_dir import RunDir
from configs import CONFIG_DIR  # the data package: found in a checkout and in an installed copy


class ConfigError(ValueError):
    pass


class _Section(BaseModel):
    model_config = ConfigDict(extra="forbid", validate_assignment=True)


def router_mismatch(z: "ZenohSettings") -> str | None:
    """A launcher that starts its own router but whose services would connect elsewhere: the problem."""
    if z.start_router and not {_port(e) for e in z.connect} & {_port(e) for e in z.router_listen}:
        return (f"zenoh.connect {z.connect} reaches none of the run's own router's endpoints zenoh.router_listen "
                f"{z.router_listen}: set one (zenoh.connect follows zenoh.router_listen when unset), or "
                f"zenoh.start_router=false to use another router")
    return None


def _port(endpoint: str) -> str:
    """``tcp/host:7447`` → ``7447``."""
    return endpoint.rpartition(":")[2]


def _local(endpoint: str) -> str:
    """A listen endpoint as a service on this machine connects to it (a wildcard host is loopback)."""
    proto, _, addr = endpoint.partition("/")
    host, _, port = addr.rpartition(":")
    return f"{proto}/127.0.0.1:{port}" if host in ("0.0.0.0", "[::]", "") else endpoint


class ZenohSettings(_Section):
    mode: Literal["peer", "client"] = "client"
    connect: list[str] = ["tcp/127.0.0.1:7447"]     # the router's endpoint(s)
    router_listen: list[str] = ["tcp/127.0.0.1:7447"]  # where `services.router` listens
    start_router: bool = True                        # false: use a router already running (e.g. zenohd)
    multicast_scouting: bool = False                 # off: only explicit endpoints, nothing leaves loopback
    router_timeout_s: float = Field(30.0, ge=0)      # a service without its router this long exits (0: waits forever)
    # routers the run's own router also connects to (a shared labeler's, on this or another machine):
    # the run keeps its own router for its traffic and reaches the labeler through it
    router_connect: list[str] = []
    # the folder `make credentials` made (deploy/security.md); empty: no authentication (loopback).
    # Set: every session logs in as its service's role, the router admits only those users and,
    # with access_control, lets each role do only what common/protocol/keys.py TOPOLOGY says (common/protocol/acl.py)
    credentials: str = ""
    access_control: bool = True
    # a router that other routers link to (a shared labeler's: services.labeler --router sets it): with
    # credentials it takes the folder's link identity (link.json's zid), which a linking router's access
    # control names — Zenoh learns a user name only from the sessions a router accepts, not from the
    # router it connects to (common/bus/credentials.py router_settings)
    serve_links: bool = False
    # credentials (the default): with no zenoh.credentials, a launcher that starts its own router makes (once)
    # and reuses <run.runs_dir>/.credentials, so no process of this machine joins the run unauthenticated.
    # none: no login anywhere (a warning says so) — for tests that open raw sessions to a run's router
    auth: Literal["credentials", "none"] = "credentials"

    @model_validator(mode="after")
    def _credentials_need_a_router(self) -> "ZenohSettings":
        if self.auth == "none" and self.credentials:
            raise ValueError("zenoh.auth=none with zenoh.credentials set: choose one")
        if self.credentials and self.mode != "client":
            raise ValueError("zenoh.credentials needs zenoh.mode=client: peers connect to each other past the "
                             "router, which is where credentials and access control are checked")
        if self.start_router and "connect" not in self.model_fields_set:   # the run's own router: where it listens
            object.__setattr__(self, "connect", [_local(e) for e in self.router_listen])
        return self


class RunSettings(_Section):
    name: str = "default"                # the run's Zenoh namespace pbrs/<name>/ and its folder
    method: MethodName = "vlm-pbrs"      # common/algo/methods.py: what each method means
    steps: int = Field(1_000_000, gt=0)   # env-step budget (paper: 1M training steps)
    seed: int = 0
    runs_dir: str = "runs"
    folder: str = ""                     # the run's folder; empty: <runs_dir>/<name> (a sweep names each cell's)
    device: Literal["auto", "cpu", "cuda"] = "auto"
    checkpoint_every_steps: int = Field(20_000, gt=0)
    follow_launcher: bool = True       # services stop when the run's launcher is gone (no orphans)
    launcher_grace_s: float = Field(5.0, gt=0)   # ... once it has been gone (router still there) this long
    report_every_s: float = Field(5.0, gt=0)     # every service's metrics, and the launcher's progress line

    @field_validator("name")
    @classmethod
    def _name_is_a_namespace(cls, name: str) -> str:
        keys.control(name)     # raises ValueError with the reason
        return name


class EnvSettings(_Section):
    task: str = "button-press"
    image_size: int = Field(300, ge=16, le=1024)   # Table 2: 300×300 (Meta-World), 360×360 (Franka Kitchen)
    shadows: bool = False                          # off: cheaper CPU rendering; the paper does not say (docs/fidelity.md)
    # paper: Meta-World's current 18-d frame ("Each observation is 18-dimensional"); full: its 39-d
    # vector (adds the previous frame and the goal position). Franka Kitchen: 59-d either way.
    observation: Literal["paper", "full"] = "paper"
    # the goal in one sentence, for a task outside the paper's table (metaworld-<name>-v3): what the VLM is
    # asked about. Empty: the paper's goal text, which a task outside its table lacks (an error).
    goal: str = ""
    # episode length: 0 is the task's own (500 Meta-World, 280 Kitchen, 50 Fetch); a user's env must give it
    episode_steps: int = Field(0, ge=0)
    camera: str = ""            # a camera of the MuJoCo model by name; empty: the family's fixed one (common/envs/)
    obs_bound: float = Field(0.0, ge=0)   # |state| an actor may send (common/protocol/provenance.py); 0: the task table's
    # --- a user's own Gymnasium env (env.task=user; common/envs/user.py, docs/tasks.md "Bring your own task") ---
    id: str = ""                # a registered Gymnasium id (module:Id-v0 imports the module registering it)
    entry_point: str = ""       # or module:Class
    kwargs: dict[str, Any] = {}  # passed to gymnasium.make / the class
    success: str = ""           # module:function, success(env, obs, info) -> bool (empty: info["is_success"/"success"])
    truth: str = ""             # module:function, truth(env, obs, info) -> (obj_to_goal, grip_to_obj); empty: no oracle
    # the policy's state and action sizes: `make up` measures a user's env once before any service starts and
    # writes them here (given ones must match); 0: not measured yet. Other tasks: from the task table
    observation_dim: int = Field(0, ge=0)
    action_dim: int = Field(0, ge=0)


class ActorSettings(_Section):
    count: int = Field(2, ge=0, le=64)            # actors the launcher starts; 0: they all join from elsewhere (--join)
    chunk_steps: int = Field(50, ge=1, le=1000)    # env steps per published chunk
    max_unacked_chunks: int = Field(2, ge=1)       # bounded lag: chunks in flight before the actor waits
    resend_after_s: float = Field(10.0, gt=0)      # unacked chunks are sent again (nothing lost if the learner restarts)
    torch_threads: int = Field(1, ge=1)
    # environments one actor process steps in lockstep, one batched policy forward per step, each its own
    # stream; actor k's environment i is seeded as single-env actor k·n + i would be (common/cores/actor.py)
    envs_per_actor: int = Field(1, ge=1, le=64)

    @property
    def envs(self) -> int:
        """Environments the launcher's actors step, all together: count × envs_per_actor."""
        return self.count * self.envs_per_actor

    @model_validator(mode="after")
    def _seeds_fit(self) -> ActorSettings:
        if self.envs > 1000:      # common/cores/actor.py env_seeds: run.seed · 1000 + the environment's index
            raise ValueError(f"actors.count × actors.envs_per_actor = {self.envs} environments: at most 1000 "
                             "(their seeds are run.seed · 1000 + index)")
        return self


class LabelerSettings(_Section):
    # oracle: privileged state, accuracy a; vllm: in-process engine (GPU); openai: any OpenAI-compatible
    # chat-completions server; transformers: a local model via transformers (CPU or GPU). See common/labeling/vlm/.
    backend: Literal["oracle", "vllm", "openai", "transformers"] = "oracle"
    name: str = "default"                  # labeler namespace: runs naming the same labeler share it
    external: bool = False                 # true: runs use a standalone labeler (`make labeler`); none is started
    accuracy: float = Field(1.0, ge=0.0, le=1.0)   # oracle ablation a: labels flipped with prob. 1-a
    order_bias: float = Field(0.0, ge=0.0, le=1.0)           # oracle: answers "image 2" regardless, this often
    no_preference_rate: float = Field(0.0, ge=0.0, le=1.0)   # oracle: answers "no preference" regardless
    first_image_bias: float = Field(0.0, ge=0.0, le=1.0)     # oracle: answers "image 1" regardless
    # oracle as a simulated VLM (common/labeling/oracle.py, noise_from_stats): "table1" — per task, the noise that
    # reproduces the paper's Table 1 (Ovis2-16B on Meta-World, Qwen3-VL-8B on Kitchen); or `stats`: the
    # [prefers image 1, prefers image 2, no preference, accuracy] a label study measured for your VLM
    profile: Literal["none", "table1"] = "none"
    stats: list[float] | None = None
    # both: each pair is asked in both orders and keeps its label only when the answers agree (else no
    # preference) — against a VLM's position bias. The label budget is in VLM calls: a round of M
    # (potential.queries_per_round) calls asks M/2 pairs twice (common/cores/labeler.py, both_orders)
    order: Literal["single", "both"] = "single"
    # the oracle's rule (common/labeling/oracle.py, preference; ours, the paper gives none): the same object state
    # within same_state_tol (m), then the same gripper state within grip_tol (unset: same_state_tol). Every
    # reader of the truth (labels, truth agreement, Φ quality's pairs and ceiling) takes both via `same_state`
    same_state_tol: float = Field(1e-3, ge=0.0)
    grip_tol: float | None = Field(None, ge=0.0)
    seed: int = 0                          # oracle noise; VLM sampling seed (vllm, transformers); run.seed unless set
    timeout_s: float = Field(30.0, gt=0)   # trainer's wait for one reply; 900 by default with a VLM / external labeler
    # the trainer's longest wait for a round's labels, retries and all, before the run fails naming the
    # labeler's last error (a VLM server gone); unset: max(300 s, 4 × timeout_s) (1 h with a VLM)
    max_silence_s: float | None = Field(None, gt=0)
    max_batch_pairs: int = Field(256, ge=1)   # pairs (from all runs) per backend call
    delay_s: float = Field(0.0, ge=0)      # added to every backend call: simulates a slow VLM (tests, studies)
    # --- VLM backends (vllm, openai, transformers) ---
    # hub id or local directory (openai: the served model name). Unset, with a VLM backend: the paper's
    # per family — AIDC-AI/Ovis2-16B (Meta-World), Qwen/Qwen3-VL-8B-Instruct (Franka Kitchen) — and the
    # sampling fields below (unless set) come from the model family's file in configs/vlm/.
    model: str = "Qwen/Qwen3-VL-8B-Instruct"
    prompt_template: str = "auto"          # auto (by task family) | metaworld | kitchen | path/to/template.yaml
    cache_path: str = "runs/labeler-cache.sqlite"   # persistent label cache; "" = in memory only
    temperature: float = Field(0.7, ge=0.0)          # Qwen3-VL generation table (appendix)
    top_p: float = Field(0.8, gt=0.0, le=1.0)        # ditto
    top_k: int = Field(20, ge=-1)                    # ditto (-1 / 0: off)
    repetition_penalty: float = Field(1.0, gt=0.0)   # ditto
    presence_penalty: float = Field(1.5, ge=-2.0, le=2.0)  # ditto
    max_tokens: int = Field(16384, ge=1)             # ditto ("output sequence length")
    # openai
    base_url: str = ""                    # …/v1 of the server (…/chat/completions is appended); openai: required
    api_key_env: str = "OPENAI_API_KEY"   # name of the environment variable holding the key (unset: no key sent)
    concurrency: int = Field(8, ge=1, le=256)        # requests in flight at once
    request_timeout_s: float = Field(600.0, gt=0)    # per HTTP request (socket connect/read)
    retries: int = Field(3, ge=0, le=20)             # extra tries on timeouts, 408/409/429/5xx, bad bodies
    retry_backoff_s: float = Field(1.0, ge=0.0)      # unusable 200 replies: first back-off, doubling (HTTP errors: the openai client's own back-off)
    # zlib level of the PNGs sent (lossless at every level). 0: stored, the least CPU per request (84 px:
    # ~0.3 ms less per image) and files ~2x larger (84 px 21 KB, 300 px 270 KB); right for a server on
    # the lab network. 6: the smallest files, for a server across a slow link.
    png_compress_level: int = Field(0, ge=0, le=9)
    extended_sampling: bool = True        # also send top_k, repetition_penalty (vLLM/SGLang/llama.cpp; hosted APIs may refuse)
    # vllm / transformers
    device: Literal["auto", "cpu", "cuda"] = "auto"  # transformers
    dtype: Literal["auto", "float32", "bfloat16", "float16"] = "auto"
    trust_remote_code: bool = False       # Ovis2 needs true
    generate_batch: int = Field(8, ge=1)  # transformers: pairs per generate call
    max_model_len: int = Field(32768, ge=256)        # vllm: prompt + answer tokens
    gpu_memory_utilization: float = Field(0.9, gt=0.0, le=1.0)   # vllm
    tensor_parallel_size: int = Field(1, ge=1)       # vllm
    image_placeholder: str = "auto"       # vllm: the model's image token text; auto from its model type

    @property
    def same_state(self) -> tuple[float, float]:
        """The oracle rule's (object, gripper) tolerances: same_state_tol, and grip_tol where it is set."""
        return self.same_state_tol, self.same_state_tol if self.grip_tol is None else self.grip_tol

    @model_validator(mode="after")
    def _vlm_settings(self) -> "LabelerSettings":
        if (self.backend != "oracle" or self.external) and "timeout_s" not in self.model_fields_set:
            object.__setattr__(self, "timeout_s", 900.0)    # a VLM batch takes minutes, not seconds
        if self.max_silence_s is None:
            object.__setattr__(self, "max_silence_s", max(300.0, 4 * self.timeout_s))
        if self.backend == "openai" and not self.external and not self.base_url:
            raise ValueError("labeler.backend=openai needs labeler.base_url, the server's …/v1 URL "
                             "(e.g. http://gpu-node:8000/v1 for `vllm serve`): there is no default")
        if self.backend == "openai" and self.base_url and not self.base_url.startswith(("http://", "https://")):
            raise ValueError(f"labeler.base_url must start with http:// or https:// (got {self.base_url!r})")
        if self.backend != "oracle" and not self.external:   # only a VLM labeler reads the template
            from common.labeling.vlm.prompts import TemplateError, check_choice

            try:
                check_choice(self.prompt_template)
            except TemplateError as e:
                raise ValueError(f"labeler.prompt_template: {e}") from None
        return self


class PotentialSettings(_Section):
    queries_per_round: int = Field(20, ge=1)      # M, Table 2
    label_every_steps: int = Field(4000, ge=1)    # K, Table 2
    query_budget: int = Field(20_000, ge=1)       # N, Table 2
    lam: float = Field(0.9, gt=0.0)               # λ, Table 2: Φ = λσ(r_ψ) < goal reward 1
    lr: float = Field(3e-4, gt=0)                 # Table 2
    kernels: list[int] = [5, 3, 3, 3]             # Table 2
    channels: list[int] = [16, 32, 64, 128]       # Table 2
    strides: list[int] = [3, 2, 2, 2]             # Table 2
    loss: Literal["ce", "mae"] = "ce"             # Eq. 3 / Eq. 4
    # sync: Algorithm 1 — collection pauses at each round's env step until r_ψ is trained and the whole
    # buffer relabelled; async: the actors never wait (throughput; falls behind with a slow VLM).
    # common/algo/schedule.py says when rounds happen.
    schedule: Literal["sync", "async"] = "sync"
    model: Literal["cnn", "resnet18"] = "cnn"     # Table 2: CNN (Meta-World), ResNet-18 (Franka Kitchen)
    # reference: RL-VLM-F's image CNN exactly (ReLU convs, one Linear; common/algo/preference.py says which
    # reading of Table 2's "output activation: sigmoid" it follows); mlp: the earlier Linear(·→256) head
    head: Literal["reference", "mlp"] = "reference"
    # How r_ψ is trained each round — not given in the paper, which takes its values from RL-VLM-F; the
    # reference's own regimen is the default (docs/fidelity.md cites its lines; common/algo/preference.py
    # fit_preferences). reference: up to max_epochs shuffled passes over the whole of 𝓓, stopping after
    # a pass whose training accuracy exceeds stop_accuracy (RL-VLM-F run.sh Meta-World reward_update=10,
    # train_PEBBLE.py's 0.97); fixed: 𝒩_r = updates_per_round random minibatches (this project's earlier).
    regimen: Literal["reference", "fixed"] = "reference"
    max_epochs: int = Field(10, ge=1)             # reference: RL-VLM-F's reward_update on Meta-World
    stop_accuracy: float = Field(0.97, gt=0, le=1)   # reference: train_PEBBLE.py learn_reward
    updates_per_round: int = Field(100, ge=1)     # 𝒩_r, regimen=fixed (not given in the paper)
    # D: RL-VLM-F's train_batch_size, 64 for its image CNN (32 for its ResNet: the resnet18 default)
    batch_size: int = Field(64, ge=1)
    # members of r_ψ, each on its own batches; Φ = λ·mean_i σ(f_i) (RL-VLM-F, PEBBLE: ensemble_size 3)
    ensemble: int = Field(3, ge=1)
    # ours, off by default (the reference has no augmentation): random shifts of up to this many pixels
    # of every training image (DrQ-style; common/algo/preference.py shift_images)
    augment_shift: int = Field(0, ge=0)
    # what the Bradley–Terry loss compares (Eq. 3): sigmoid, σ(f) of the bounded output (our reading of Table
    # 2's "output activation: sigmoid", as RL-VLM-F's tanh); logit, f itself (σ only in Φ = λσ(f))
    loss_on: Literal["sigmoid", "logit"] = "sigmoid"
    # ours, beyond the paper: Φ = λσ((f − μ)/s) with μ, s of f over the images the run has seen, set each round
    standardize: bool = False
    reservoir_size: int = Field(20_000, ge=2)     # image buffer 𝓘, uniform over all seen images
    # ours, beyond the paper, off by default: the frames of demo_episodes noisy scripted-expert episodes
    # (Gaussian action noise demo_noise, seeds no actor or held-out trajectory uses), rendered once at the
    # trainer's start, which each label round draws a demo_share of its pairs' frames from — labels only,
    # never SAC's replay. Random exploration almost never moves the object, so without them no label says
    # which of two frames has the object further along (docs/results, 2026-12-20: Φ ranks the object's
    # phase backwards); a task needs a scripted expert (every paper task has one).
    demo_episodes: int = Field(0, ge=0)
    demo_noise: float = Field(0.3, ge=0)
    # half: door-open's last-5 ρ ÷ ceiling, seeds 0 and 1, was 0.61 and 0.01 with a quarter, 0.54 and 0.79 with
    # half (docs/results/2026-12-20-phi-quality-and-shaping.md, "How many demo frames")
    demo_share: float = Field(0.5, ge=0, le=1)
    # and a demo_pair_share of whole pairs with both frames from them (after the per-frame draw): a frame pair
    # where only one is a demo frame says "further along beats not started", never which of two frames of the
    # object's own phase is further (1 pair in 16 at demo_share 0.25)
    demo_pair_share: float = Field(0.0, ge=0, le=1)
    # 0: a whole demo pair's two frames are drawn uniformly from the pool. W > 0: the second frame is one to W
    # steps before or after the first in the same episode, so every phase of the expert's trajectory gets
    # pairs inside it, its share as long as the phase (drawn uniformly, on drawer-open only ~1 % of a run's
    # labelled pairs had both frames after the drawer started to move: docs/results, 2026-12-21)
    demo_pair_window: int = Field(0, ge=0)
    torch_threads: int = Field(1, ge=1)
    # (D_obj, D_grip): the distances at which the truth potential's progress is 0 (common/algo/pbrs.py
    # truth_progress; run.method=pbrs-truth, and the trainer's comparison of r_ψ with it). Empty: measured
    # (mean distances at 5 seeded resets) — for pbrs-truth by the launcher before any service starts, into
    # the run's config.yaml as it does a user env's sizes; for a labelled method by its trainer at start.
    truth_scale: list[float] = []

    @model_validator(mode="after")
    def _same_depth(self) -> "PotentialSettings":
        if not (len(self.kernels) == len(self.channels) == len(self.strides)):
            raise ValueError("kernels, channels and strides must have the same length")
        if self.truth_scale and (len(self.truth_scale) != 2 or min(self.truth_scale) <= 0):
            raise ValueError(f"truth_scale must be two distances > 0 [D_obj, D_grip] (or empty: measured), "
                             f"got {self.truth_scale}")
        if self.demo_pair_window and not (self.demo_episodes and self.demo_pair_share):
            raise ValueError(f"demo_pair_window={self.demo_pair_window} draws whole demo pairs: it needs "
                             f"demo_episodes > 0 and demo_pair_share > 0 (got {self.demo_episodes} and "
                             f"{self.demo_pair_share}), or it does nothing")
        return self


class SACSettings(_Section):
    hidden: int = Field(256, ge=1)                  # Table 3
    layers: int = Field(3, ge=1)                    # Table 3
    actor_lr: float = Field(3e-4, gt=0)             # Table 3: 3e-4 (Meta-World), 1e-3 (Franka Kitchen)
    critic_lr: float = Field(3e-4, gt=0)            # Table 3
    alpha_lr: float = Field(3e-4, gt=0)
    batch_size: int = Field(512, ge=1)              # Table 3
    init_temperature: float = Field(0.1, gt=0)      # Table 3
    tau: float = Field(0.005, gt=0, le=1)           # Table 3: 0.005 (Meta-World), 0.001 (Franka Kitchen)
    target_update_every: int = Field(2, ge=1)       # Table 3
    gamma: float = Field(0.99, gt=0, le=1)          # Table 3, γ
    replay_capacity: int = Field(200_000, ge=1)     # Table 3: 200k (RL-VLM-F, VLM-PBRS), 1M (sparse, dense)
    initial_exploration_steps: int = Field(10_000, ge=0)  # Table 3
    updates_per_step: float = Field(1.0, gt=0)      # replay ratio 𝒩_π / T
    policy_publish_every: int = Field(250, ge=1)    # gradient updates between policy broadcasts
    relabel_batch: int = Field(1024, ge=1)          # images per Φ-recompute slice between updates
    # where the replay's arrays live. disk: memory-mapped files in <run folder>/replay/ (resident
    # memory is the page cache's share; a restarted learner reopens it with everything it had
    # acknowledged) — what the paper profile needs: Table 3's 200k transitions at 300 px are 54 GB of
    # images. memory: plain arrays, lost at a restart; for small runs (configs/smoke.yaml).
    replay_storage: Literal["memory", "disk"] = "disk"
    # disk: a run that ends ok deletes its replay/ (54 GB at the paper's settings; only a restart reads it);
    # true keeps it. A failed or interrupted run always keeps it, for the run's resumption.
    keep_replay: bool = False
    # fp32 matmuls of the SAC update (common/algo/sac.py). ieee: exact fp32. reduced: the device's fast fp32
    # matmul: bfloat16 products with fp32 sums on a CPU with AMX or AVX512-BF16 (the launcher refuses it
    # on one without), TF32 on CUDA. Weights, Adam and all elementwise maths stay fp32.
    matmul_precision: Literal["ieee", "reduced"] = "ieee"
    torch_threads: int = Field(1, ge=1)


class EvalSettings(_Section):
    every_steps: int = Field(10_000, ge=1)     # evaluated at each multiple of it, and at run.steps
    episodes: int = Field(10, ge=1)
    # at the budget the launcher waits up to this long for the evaluation at run.steps before it stops
    final_wait_s: float = Field(300.0, ge=0)
    # a video of evaluation episode 0 (runs/<RUN>/videos/, common/cores/video.py): at the final evaluation, and
    # with video_every also at each of its multiples; false: none
    video: bool = True
    video_every: int | None = Field(None, ge=1)


class Config(_Section):
    run: RunSettings = RunSettings()
    zenoh: ZenohSettings = ZenohSettings()
    env: EnvSettings = EnvSettings()
    actors: ActorSettings = ActorSettings()
    labeler: LabelerSettings = LabelerSettings()
    potential: PotentialSettings = PotentialSettings()
    sac: SACSettings = SACSettings()
    eval: EvalSettings = EvalSettings()

    @model_validator(mode="after")
    def _consistent(self) -> "Config":
        from common.envs import MissingGoal, UnknownTask, is_user_task, task_spec  # envs imports heavy modules lazily

        try:
            if self.env.id or self.env.entry_point:
                if "task" not in self.env.model_fields_set:     # env.id alone: the task is the user's own
                    object.__setattr__(self.env, "task", "user")
            elif not is_user_task(self.env.task):
                task_spec(self.env.task, self.env.goal or None, require_goal=True)
            spec = self.task_spec()
        except (UnknownTask, MissingGoal) as e:
            raise ValueError(str(e)) from None
        except ValueError as e:
            raise ValueError(f"env: {e}") from None
        if not spec.goal:
            raise ValueError(f"task {spec.name!r} needs its goal in one sentence: env.goal=\"<what the robot "
                             "should achieve>\" (the VLM is asked about it)")
        if spec.truth_rule == "none" and self.uses_labels and self.labeler.backend == "oracle":
            raise ValueError(f"labeler.backend=oracle needs the env's ground truth and {spec.user.what} has no "
                             "env.truth=module:function (truth(env, obs, info) -> (obj_to_goal, grip_to_obj)); "
                             "give one, or label with a VLM (labeler.backend=openai|vllm|transformers)")
        if spec.truth_rule == "none" and self.method.potential_scale == "truth":
            raise ValueError(f"run.method={self.run.method} needs the env's ground truth and {spec.user.what} has no "
                             "env.truth=module:function (truth(env, obs, info) -> (obj_to_goal, grip_to_obj))")
        if spec.name != self.env.task:       # metaworld-button-press-v3 is the paper's button-press
            object.__setattr__(self.env, "task", spec.name)
        # The paper's per-family and per-method values, wherever the user did not set the field.
        if spec.family == "kitchen":
            _default(self.env, "image_size", 360)          # Table 2
            _default(self.sac, "actor_lr", 1e-3)           # Table 3
            _default(self.sac, "tau", 0.001)               # Table 3
            _default(self.potential, "model", "resnet18")  # Table 2
        if self.potential.model == "resnet18":
            _default(self.potential, "batch_size", 32)     # RL-VLM-F's train_batch_size for its ResNet
        _default(self.sac, "replay_capacity", self.method.replay_capacity)   # Table 3, per method
        _default(self.labeler, "seed", self.run.seed)   # each seed its own label noise, not one shared sequence
        lab = self.labeler
        if lab.order_bias + lab.no_preference_rate + lab.first_image_bias > 1:
            raise ValueError("labeler.order_bias + labeler.no_preference_rate + labeler.first_image_bias must be <= 1")
        if lab.profile != "none" or lab.stats is not None:
            from common.labeling.oracle import calibrated_noise

            calibrated_noise(lab, self.env.task)      # the profile's or the statistics' noise, checked now
        if lab.order == "both" and self.potential.queries_per_round % 2:
            raise ValueError(f"labeler.order=both asks each pair twice: potential.queries_per_round (M, in VLM calls) "
                             f"must be even, got {self.potential.queries_per_round}")
        if self.labeler.backend != "oracle":
            _default(self.labeler, "model", VLM_BY_FAMILY[spec.family])     # the paper's labeler per family
            family = vlm_family(self.labeler.model)
            for name, value in (family or {}).get("sampling", {}).items():
                _default(self.labeler, name, value)
        if self.sac.batch_size > self.sac.replay_capacity:
            raise ValueError(f"sac.batch_size {self.sac.batch_size} > sac.replay_capacity {self.sac.replay_capacity}: "
                             "the learner could never sample a batch")
        if self.uses_labels:
            problem = preference_model_problem(self.env.image_size, self.potential)
            if problem:
                raise ValueError(problem)
        return self

    def task_spec(self):
        """The run's task (``common.envs.spec_of``): the task table's, with env.episode_steps, env.camera,
        env.obs_bound; a user's env from its settings. Services build their env and read sizes from it."""
        from common.envs import spec_of

        return spec_of(self.env)

    def warnings(self) -> list[str]:
        """Combinations that run but are probably not what the user meant (the launcher prints them)."""
        out = []
        if not self.uses_labels and (self.labeler.backend != "oracle" or self.labeler.external):
            out.append(f"run.method={self.run.method} learns no r_ψ: labeler.backend={self.labeler.backend} "
                       f"{'(external) ' if self.labeler.external else ''}is not used")
        spec = self.task_spec()
        if self.uses_labels and spec.family == "kitchen" and self.potential.model == "cnn":
            out.append("potential.model=cnn on a Franka Kitchen task: the paper uses resnet18 there (Table 2)")
        from common.envs import oracle_check_status

        status = oracle_check_status(spec)
        if status in ("failed", "not checked"):
            out.append(f"env.task={self.env.task}: its oracle rule {spec.truth_rule} {status} the expert check "
                       "(make tasks; make tasks-check): oracle labels and the progress metrics may not order its progress")
        if self.labeler.backend != "oracle" and vlm_family(self.labeler.model) is None:
            out.append(f"labeler.model={self.labeler.model}: no sampling defaults known for this model "
                       "(configs/vlm/); using the paper's Qwen3-VL table")
        if self.run.steps <= self.sac.initial_exploration_steps:
            out.append(f"run.steps {self.run.steps} <= sac.initial_exploration_steps "
                       f"{self.sac.initial_exploration_steps}: the run ends before SAC's first update")
        return out

    @property
    def uses_labels(self) -> bool:
        """Methods that learn r_ψ from preference labels need images, a labeler and a trainer."""
        return self.method.uses_labels

    @property
    def method(self) -> Method:
        return METHODS[self.run.method]

    @property
    def has_truth(self) -> bool:
        """The task's actors publish a real truth (obj_to_goal, grip_to_obj): not a user env without env.truth."""
        return self.task_spec().truth_rule != "none"

    def bus_options(self) -> dict[str, Any]:
        """How a service of this run connects: follow the run's launcher unless told not to."""
        return {"follow_launcher": self.run.name if self.run.follow_launcher else None,
                "launcher_grace_s": self.run.launcher_grace_s}

    def resolved_device(self) -> str:
        if self.run.device != "auto":
            return self.run.device
        import torch

        return "cuda" if torch.cuda.is_available() else "cpu"

    def run_dir(self) -> Path:
        return Path(self.run.folder) if self.run.folder else Path(self.run.runs_dir) / self.run.name

    @property
    def files(self) -> RunDir:
        """Every file of this run's folder by name (common/run_dir.py)."""
        return RunDir(self.run_dir())


# the paper's; Fetch and a user's env (not in the paper): the newer, general one
VLM_BY_FAMILY = {"metaworld": "AIDC-AI/Ovis2-16B", "kitchen": "Qwen/Qwen3-VL-8B-Instruct",
                 "fetch": "Qwen/Qwen3-VL-8B-Instruct", "user": "Qwen/Qwen3-VL-8B-Instruct"}


def vlm_family(model: str) -> dict[str, Any] | None:
    """The configs/vlm/<family>.yaml whose ``match`` substrings occur in the model name, or None."""
    name = model.lower()
    for path in sorted((CONFIG_DIR / "vlm").glob("*.yaml")):
        family = yaml.safe_load(path.read_text()) or {}
        if any(m in name for m in family.get("match", [])):
            return family
    return None


def preference_model_problem(image_size: int, p: "PotentialSettings") -> str | None:
    """Why r_ψ cannot be built for this image size, found by arithmetic (no torch), or None."""
    if p.model == "resnet18":
        return None if image_size >= 32 else (f"env.image_size {image_size} is too small for ResNet-18 "
                                              "(potential.model=resnet18 needs >= 32)")
    n = image_size
    for k, s in zip(p.kernels, p.strides):
        n = (n - k) // s + 1      # an unpadded convolution's output size
        if n < 1:
            return (f"env.image_size {image_size} is too small for the preference CNN (potential.kernels "
                    f"{p.kernels}, strides {p.strides}): raise env.image_size or change the kernels/strides")
    return None


def _default(section: BaseModel, name: str, value: Any) -> None:
    """Set a field to a derived default unless it was given explicitly."""
    if name not in section.model_fields_set:
        object.__setattr__(section, name, value)


def _set_path(tree: dict[str, Any], dotted: str, value: Any) -> None:
    parts = dotted.split(".")
    node = tree
    for p in parts[:-1]:
        node = node.setdefault(p, {})
        if not isinstance(node, dict):
            raise ConfigError(f"{dotted}: {p} is not a section")
    node[parts[-1]] = value


def _merge(base: dict[str, Any], top: dict[str, Any]) -> dict[str, Any]:
    out = dict(base)
    for k, v in top.items():
        out[k] = _merge(out[k], v) if isinstance(v, dict) and isinstance(out.get(k), dict) else v
    return out


def read_yaml_mapping(path: Path, error: type[Exception] = ConfigError, what: str = "config",
                      shape: str = "top level must be a mapping") -> dict[str, Any]:
    """A YAML file whose top level is a mapping (configs, experiment specs); ``error`` says why not."""
    try:
        data = yaml.safe_load(Path(path).read_text()) or {}
    except (OSError, yaml.YAMLError) as e:
        raise error(f"cannot read {what} {path}: {e}") from None
    if not isinstance(data, dict):
        raise error(f"{path}: {shape}")
    return data


def default_profile() -> str:
    """`paper` (the paper's values) where CUDA is present, `cpu` otherwise."""
    try:
        import torch

        return "paper" if torch.cuda.is_available() else "cpu"
    except ImportError:
        return "cpu"


def parse_override(item: str) -> tuple[str, Any]:
    if "=" not in item:
        raise ConfigError(f"override {item!r} is not of the form section.field=value")
    key, raw = item.split("=", 1)
    try:
        value = yaml.safe_load(raw) if raw != "" else ""
    except yaml.YAMLError:
        value = raw
    return key.strip(), value


def profile_reason(profile: str | None = None) -> str:
    """Which profile a config is built from, and why — the launcher says it at start."""
    chosen = resolve_profile(profile)
    if profile:
        return f"profile {chosen} (asked for)"
    if os.environ.get("PBRS_PROFILE"):
        return f"profile {chosen} (from $PBRS_PROFILE)"
    if chosen == "paper":
        return "profile paper (the paper's values: the default where CUDA is present; PROFILE=cpu for CPU scale)"
    return "profile cpu (CPU scale: the default without CUDA; PROFILE=paper for the paper's values)"


def resolve_profile(profile: str | None = None) -> str:
    """The profile a config is built from: the one asked for, else $PBRS_PROFILE, else the default."""
    return profile or os.environ.get("PBRS_PROFILE") or default_profile()


def profile_path(profile: str) -> Path:
    path = CONFIG_DIR / f"{profile}.yaml"
    if not path.exists():
        known = sorted(p.stem for p in CONFIG_DIR.glob("*.yaml"))
        raise ConfigError(f"unknown profile {profile!r}; known: {', '.join(known)}")
    return path


def config_layers(profile: str | None = None, files: list[str | Path] = (),
                  overrides: list[str] = ()) -> list[tuple[str, dict[str, Any]]]:
    """What a config is built from, in order, each layer over the ones before: the profile's file, each
    ``--config`` file, the overrides — (where it came from, its mapping)."""
    profile = resolve_profile(profile)
    path = profile_path(profile)
    layers = [(f"profile {profile} ({path.relative_to(CONFIG_DIR.parent)})", read_yaml_mapping(path))]
    layers += [(f"file {f}", read_yaml_mapping(Path(f))) for f in files]
    for item in overrides:
        key, value = parse_override(item)
        tree: dict[str, Any] = {}
        _set_path(tree, key, value)
        layers.append((f"override {item}", tree))
    return layers


DERIVED = {"run.name": "derived (the task, the seed and the start time)"}


def config_sources(cfg: Config, profile: str | None = None, files: list[str | Path] = (),
                   overrides: list[str] = ()) -> list[tuple[str, Any, str]]:
    """(field, value, where it came from) for every field whose value is not its default in common/config.py
    (the paper's): the last layer that set it (``config_layers``), else "derived" — a value the config
    derives (per method, per family, per model: ``Config``'s validator)."""
    given: dict[str, str] = {}

    def walk(node: dict[str, Any], prefix: str, where: str) -> None:
        for k, v in node.items():
            if isinstance(v, dict) and v and f"{prefix}{k}" not in ("env.kwargs",):
                walk(v, f"{prefix}{k}.", where)
            else:
                given[f"{prefix}{k}"] = where

    for where, layer in config_layers(profile, files, overrides):
        walk(layer, "", where)
    out = []
    for section_name, field in type(cfg).model_fields.items():
        section = getattr(cfg, section_name)
        if not isinstance(section, BaseModel):
            continue
        for name, info in type(section).model_fields.items():
            value = getattr(section, name)
            default = info.get_default(call_default_factory=True)
            if value != default:
                key = f"{section_name}.{name}"
                out.append((key, value, given.get(key, DERIVED.get(key, "derived (common/config.py: per method, "
                                                                          "task family, model or another field)"))))
    return out


def load_config(profile: str | None = None, files: list[str | Path] = (), overrides: list[str] = ()) -> Config:
    """Build the config from profile, files and ``a.b=c`` overrides; raise ConfigError if invalid."""
    tree: dict[str, Any] = {}
    for _, layer in config_layers(profile, files, overrides):
        tree = _merge(tree, layer)
    try:
        return Config.model_validate(tree)
    except ValidationError as e:
        lines = []
        for err in e.errors():
            where = ".".join(str(p) for p in err["loc"]) or "config"
            if err["type"] == "extra_forbidden":
                lines.append(f"  {where}: {_unknown_field(err['loc'])}")
                continue
            got = f" (got {err['input']!r})" if "input" in err and not isinstance(err["input"], dict) else ""
            lines.append(f"  {where}: {err['msg'].removeprefix('Value error, ')}{got}")
        raise ConfigError("invalid config:\n" + "\n".join(lines)) from None


def _unknown_field(loc: tuple) -> str:
    """'unknown field' with the valid names of its section and the nearest one, if any is close."""
    import difflib

    model: type[BaseModel] = Config
    for part in loc[:-1]:
        model = model.model_fields[part].annotation
    valid = list(model.model_fields)
    what = "section" if model is Config else f"field of {loc[-2]}"
    close = difflib.get_close_matches(str(loc[-1]), valid, n=1, cutoff=0.6)
    hint = f"did you mean {close[0]!r}? " if close else ""
    return f"unknown {what} {loc[-1]!r}; {hint}valid: {', '.join(valid)}"


def dump_config(cfg: Config, path: Path) -> None:
    from common.durable import write_atomic

    write_atomic(path, yaml.safe_dump(cfg.model_dump(mode="json"), sort_keys=False))
