"""Config: paper defaults, profiles, overrides, clear errors naming the field."""

import pytest

from common.config import ConfigError, load_config


def test_paper_defaults():
    cfg = load_config("paper")
    assert (cfg.sac.hidden, cfg.sac.layers, cfg.sac.batch_size, cfg.sac.actor_lr) == (256, 3, 512, 3e-4)
    assert (cfg.sac.gamma, cfg.sac.init_temperature, cfg.sac.tau, cfg.sac.target_update_every) == (0.99, 0.1, 0.005, 2)
    assert cfg.sac.initial_exploration_steps == 10_000 and cfg.sac.replay_capacity == 200_000
    p = cfg.potential
    assert (p.queries_per_round, p.label_every_steps, p.query_budget, p.lam) == (20, 4000, 20_000, 0.9)
    assert (p.kernels, p.channels, p.strides) == ([5, 3, 3, 3], [16, 32, 64, 128], [3, 2, 2, 2])
    assert cfg.env.image_size == 300


def test_cpu_profile_shrinks_and_overrides_win():
    cfg = load_config("cpu", overrides=["run.steps=1234", "actors.count=3", "labeler.accuracy=0.7"])
    assert cfg.env.image_size < 300 and cfg.sac.replay_capacity < 200_000
    assert (cfg.run.steps, cfg.actors.count, cfg.labeler.accuracy) == (1234, 3, 0.7)


@pytest.mark.parametrize("override, field", [
    ("sac.batch_size=-1", "sac.batch_size"),
    ("labeler.accuracy=1.5", "labeler.accuracy"),
    ("sac.nonsense=1", "sac.nonsense"),
    ("env.task=fly-to-moon", "fly-to-moon"),
    ("potential.kernels=[5,3]", "same length"),
    ("run.steps=many", "run.steps"),
    ("potential.demo_pair_window=8", "demo_pair_window=8 draws whole demo pairs"),    # no pool, no pairs
])
def test_invalid_config_names_the_field(override, field):
    with pytest.raises(ConfigError, match=field.replace(".", r"\.")):
        load_config("paper", overrides=[override])


def test_unknown_profile_lists_known_ones():
    with pytest.raises(ConfigError, match="cpu"):
        load_config("nope")


def test_override_without_equals_sign():
    with pytest.raises(ConfigError, match="section.field=value"):
        load_config("paper", overrides=["run.steps"])


def test_wrong_task_or_method_lists_the_valid_ones():
    with pytest.raises(ConfigError) as e:
        load_config("paper", overrides=["run.method=magic"])
    assert all(m in str(e.value) for m in ("sparse", "dense", "rl-vlm-f", "vlm-pbrs"))
    with pytest.raises(ConfigError) as e:
        load_config("paper", overrides=["env.task=fly"])
    assert all(t in str(e.value) for t in ("button-press", "door-open", "microwave", "top-burner"))


def test_kitchen_and_method_defaults_follow_the_paper_unless_set():
    k = load_config("paper", overrides=["env.task=microwave"])
    assert (k.env.image_size, k.sac.actor_lr, k.sac.tau, k.potential.model) == (360, 1e-3, 0.001, "resnet18")
    assert k.sac.replay_capacity == 200_000
    s = load_config("paper", overrides=["run.method=sparse", "env.task=microwave", "sac.tau=0.01"])
    assert s.sac.replay_capacity == 1_000_000 and s.sac.tau == 0.01 and not s.uses_labels


def test_vlm_defaults_follow_the_task_family_as_in_the_paper():
    mw = load_config("paper", overrides=["labeler.backend=openai", "labeler.base_url=http://vlm:8000/v1", "env.task=button-press"]).labeler
    assert mw.model == "AIDC-AI/Ovis2-16B" and mw.temperature == 0.0 and mw.max_tokens == 1024  # Ovis2 card
    assert mw.trust_remote_code is True
    kit = load_config("paper", overrides=["labeler.backend=openai", "labeler.base_url=http://vlm:8000/v1", "env.task=microwave"]).labeler
    assert kit.model == "Qwen/Qwen3-VL-8B-Instruct"
    assert (kit.temperature, kit.top_p, kit.top_k, kit.presence_penalty, kit.max_tokens) == (0.7, 0.8, 20, 1.5, 16384)
    mine = load_config("paper", overrides=["labeler.backend=openai", "labeler.base_url=http://vlm:8000/v1", "labeler.model=AIDC-AI/Ovis2-8B",
                                           "labeler.temperature=0.3"]).labeler
    assert mine.temperature == 0.3 and mine.max_tokens == 1024          # an explicit value wins
    oracle = load_config("paper").labeler
    assert oracle.model == "Qwen/Qwen3-VL-8B-Instruct" and oracle.temperature == 0.7   # untouched
    cfg = load_config("paper", overrides=["labeler.backend=openai", "labeler.base_url=http://vlm:8000/v1", "labeler.model=my-vlm"])
    assert any("no sampling defaults known" in w for w in cfg.warnings())


def test_every_profile_is_a_file_and_dry_run_says_where_each_value_came_from(tmp_path):
    """paper is a file like cpu and smoke; config_sources names, for every value beyond common/config.py's
    defaults, the layer that set it (the profile file, a --config file, an override) or that it was derived."""
    from common.config import CONFIG_DIR, config_sources

    assert (CONFIG_DIR / "paper.yaml").exists()
    assert load_config("paper").model_dump() == load_config("paper", overrides=[]).model_dump()
    extra = tmp_path / "extra.yaml"
    extra.write_text("sac:\n  batch_size: 128\n")
    cfg = load_config("cpu", [extra], ["run.steps=9000", "env.task=microwave"])
    where = {k: w for k, _, w in config_sources(cfg, "cpu", [extra], ["run.steps=9000", "env.task=microwave"])}
    assert where["run.steps"] == "override run.steps=9000"
    assert where["env.image_size"].startswith("profile cpu")
    assert where["sac.batch_size"] == f"file {extra}"                 # the file over the profile's 256
    assert where["potential.model"].startswith("derived")              # Franka Kitchen: ResNet-18
    assert "sac.gamma" not in where                                    # the paper's value: not listed
    assert config_sources(load_config("paper"), "paper") == [] or all(
        w.startswith("derived") for _, _, w in config_sources(load_config("paper"), "paper"))


def _fidelity_rows():
    """(config key, the default fidelity.md gives) for each table row that names one config key and one number."""
    import re
    from pathlib import Path

    text = (Path(__file__).resolve().parents[1] / "docs" / "fidelity.md").read_text(encoding="utf-8")
    for line in text.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if len(cells) != 4:
            continue
        keys = re.findall(r"`([a-z_]+\.[a-z_]+)`", cells[1])
        number = cells[2].split("(")[0].replace(",", "").strip()
        if len(keys) == 1 and re.fullmatch(r"-?[0-9.]+(e-?[0-9]+)?", number):
            yield keys[0], float(number)


def test_the_fidelity_tables_state_the_paper_profiles_defaults():
    # docs/fidelity.md's "default" column is what load_config("paper") holds, for every row it gives a number
    cfg = load_config("paper").model_dump()
    rows = list(_fidelity_rows())
    assert len(rows) >= 12, rows           # the parser still reads the tables
    wrong = [(k, v, cfg[k.split(".")[0]][k.split(".")[1]]) for k, v in rows
             if float(cfg[k.split(".")[0]][k.split(".")[1]]) != v]
    assert not wrong, f"docs/fidelity.md disagrees with the paper profile (key, doc, config): {wrong}"
