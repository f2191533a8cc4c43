import csv
import os
import time
from pathlib import Path

import pytest
from hypothesis import settings

# Fuzzing depth: `make test` (and CI) runs 150 examples per fuzzed test; `make test-fast` sets
# PBRS_TEST_PROFILE=fast for 25, enough to catch a regression in the inner loop.
settings.register_profile("full", max_examples=150)
settings.register_profile("fast", max_examples=25)
settings.load_profile(os.environ.get("PBRS_TEST_PROFILE", "full"))

os.environ.setdefault("MUJOCO_GL", "egl")
# One torch thread per test process, as every service runs (sac.torch_threads, potential.torch_threads …):
# torch's default, a thread per core, spins against the other test workers — on 2 busy cores it made the SAC
# core tests 8× and the preference-CNN test 20× slower.
os.environ.setdefault("OMP_NUM_THREADS", "1")


@pytest.fixture(scope="session", autouse=True)
def _simulators_built_once():
    """What every env construction rebuilds from the same inputs, built once per test process; each env still
    gets its own copy, built, wrapped and seeded by its library's own code. The services (and the system
    tests' processes) are not touched.

    * Meta-World's MT1 benchmark for (task, seed): ``gym.make("Meta-World/MT1", env_name, seed)`` builds it —
      50 seeded object positions, drawn by resetting a throw-away env 51 times (~0.55 s of CPU, most of a
      construction). Its tasks are a pure function of (task, seed), immutable records.
    * A MuJoCo model compiled from an XML file (``MjModel.from_xml_path``, ~0.15 s each, 60-odd in the env
      tests): each caller gets a copy of the model compiled at the file's first load (``copy.copy``: an exact
      ``mj_copyModel``, ~12 ms), so the camera turns and hidden markers one env sets stay its own."""
    import copy
    import functools

    import mujoco

    compile_xml = mujoco.MjModel.from_xml_path

    @functools.lru_cache(maxsize=None)
    def compiled(path: str, mtime_ns: int, size: int):
        return compile_xml(path)

    def from_xml_path(filename, assets=None):
        if assets is not None:                     # in-memory files: compiled as asked, never cached
            return compile_xml(filename, assets)
        st = os.stat(filename)
        return copy.copy(compiled(os.path.abspath(filename), st.st_mtime_ns, st.st_size))

    mujoco.MjModel.from_xml_path = staticmethod(from_xml_path)
    try:
        import metaworld
    except ImportError:
        metaworld = None
    if metaworld is not None:
        built = metaworld.MT1

        @functools.lru_cache(maxsize=None)
        def seeded(env_name, seed):
            return built(env_name, seed=seed)

        def mt1(env_name, seed=None):
            return built(env_name, seed=seed) if seed is None else seeded(env_name, seed)

        metaworld.MT1 = mt1
    yield
    mujoco.MjModel.from_xml_path = staticmethod(compile_xml)
    if metaworld is not None:
        metaworld.MT1 = built


@pytest.fixture(scope="session")
def task_envs():
    """``get(task, seed=1)``: a TaskEnv without rendering, one per (task, seed) for every test of this test
    process that only resets and steps it (Meta-World builds MT1's 50 seeded tasks and its model per
    construction: ~0.7 s of CPU each). A test that needs a fresh history (a seed's first resets, stepping
    before any reset) builds its own. Tests that use it are grouped on one xdist worker
    (``pytest.mark.xdist_group("envs")``, with ``--dist loadgroup``), so each is built once per run."""
    from common.envs import TaskEnv

    cache = {}

    def get(task: str, seed: int = 1):
        if (task, seed) not in cache:
            cache[task, seed] = TaskEnv(task, image_size=16, seed=seed, render=False)
        return cache[task, seed]

    yield get
    for env in cache.values():
        env.close()


def raw_client(endpoint: str, user: str | None = None, password: str | None = None, *, timeout_ms: int = 1000):
    """A bare Zenoh client session to ``endpoint`` (no Bus, no role), logged in as ``user`` when given: what an
    outsider on the network can open. Raises zenoh.ZError when the router refuses it."""
    import json

    import zenoh

    conf = zenoh.Config()
    conf.insert_json5("mode", '"client"')
    conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
    conf.insert_json5("connect/timeout_ms", str(timeout_ms))
    conf.insert_json5("scouting/multicast/enabled", "false")
    if user is not None:
        conf.insert_json5("transport/auth/usrpwd/user", json.dumps(user))
        conf.insert_json5("transport/auth/usrpwd/password", json.dumps(password))
    return zenoh.open(conf)


from common.runtime import free_port  # noqa: E402 — one helper; the tests import it from here too


def wait_for(pred, timeout: float = 5.0, every: float = 0.02) -> bool:
    """Poll ``pred`` until it is true (True) or ``timeout`` seconds pass (False)."""
    deadline = time.monotonic() + timeout
    while time.monotonic() < deadline:
        if pred():
            return True
        time.sleep(every)
    return False


def metric_values(path: Path, source: str, metric: str) -> list[float]:
    """Every value a run's metrics.csv holds for one source and metric, in order."""
    if not path.exists():
        return []
    with open(path) as f:
        return [float(r["value"]) for r in csv.DictReader(f) if r["source"] == source and r["metric"] == metric]


def run_pids(run_dir: Path) -> dict[str, int]:
    """The launcher's ``<service> <pid>`` file of a run, as a map."""
    text = (run_dir / "pids").read_text() if (run_dir / "pids").exists() else ""
    return {w[0]: int(w[1]) for w in (ln.split() for ln in text.splitlines()) if len(w) == 2}


@pytest.fixture()
def zenoh_router():
    """A Zenoh router on a free loopback port, multicast off; yields its endpoint."""
    import zenoh

    from common.bus.transport import zenoh_config
    from common.config import ZenohSettings

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = ZenohSettings(connect=[endpoint], router_listen=[endpoint])
    router = zenoh.open(zenoh_config(settings, mode="router", listen=[endpoint]))
    yield settings
    router.close()


# ------------------------------------------------------------------ a credentials folder and its router

@pytest.fixture(scope="module")
def creds(tmp_path_factory):
    from common.bus import credentials

    folder = tmp_path_factory.mktemp("acl") / "credentials"
    credentials.write_credentials(folder, ["tcp/127.0.0.1:7447"])
    return folder


@pytest.fixture()
def secure_router(creds):
    import zenoh

    from common.bus.transport import zenoh_config
    from common.config import ZenohSettings

    endpoint = f"tcp/127.0.0.1:{free_port()}"
    settings = ZenohSettings(connect=[endpoint], router_listen=[endpoint], credentials=str(creds), router_timeout_s=2)
    router = zenoh.open(zenoh_config(settings, mode="router", listen=[endpoint]))
    yield settings
    router.close()
