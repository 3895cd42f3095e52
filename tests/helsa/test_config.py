"""The Hydra config tree (`conf/`) and `helsa_torchrl.config`: composition, schema checks, validation."""

from __future__ import annotations

import shutil
import subprocess
import sys
from dataclasses import fields
from pathlib import Path

import pytest
from omegaconf import OmegaConf

from helsa_torchrl.config import (
    EnvSchema,
    TrainConfig,
    conf_dir,
    config_from_dict,
    config_to_dict,
    env_kwargs,
    load_config,
    validate,
)
from mapf_regions_env.config import EnvConfig, OptionsConfig

REPO = Path(__file__).resolve().parents[2]
EXPERIMENTS = sorted(p.stem for p in (conf_dir() / "experiment").glob("*.yaml"))
REQUIRED = {
    "smoke",
    "quickstart",
    "paper",
    "coma",
    "coma_comm",
    "coma_comm_attention",
    "coma_flat",
    "coma_comm_flat",
    "coma_comm_attention_flat",
    "region_sweep",
    "pretrained",  # the shipped checkpoints' recipes (helsa_torchrl.checkpoints.SHIPPED)
    "pretrained_controller",
    "pretrained_flat",
    "variant_coma",
    "variant_coma_comm",
}


@pytest.fixture(scope="module")
def base():
    return load_config([])


def with_(cfg, **updates):
    """A copy of `cfg` with dotted keys set (through the schema, so types are still checked)."""
    out = cfg.copy()
    for key, value in updates.items():
        OmegaConf.update(out, key.replace("__", "."), value, merge=False)
    return out


def test_conf_dir_is_the_repo_tree():
    assert conf_dir() == REPO / "conf"
    assert (conf_dir() / "config.yaml").is_file()


def test_every_experiment_is_global_composes_and_validates(checkpoint):
    assert REQUIRED <= set(EXPERIMENTS)
    needs_controller = {"upper"}  # lower_checkpoint=PATH is required on the command line
    for name in EXPERIMENTS:
        first = (conf_dir() / "experiment" / f"{name}.yaml").read_text().splitlines()[0]
        assert first == "# @package _global_", name
        extra = [f"lower_checkpoint={checkpoint}"] if name in needs_controller else []
        cfg = load_config([f"+experiment={name}", *extra])
        validate(cfg)
        assert cfg.name == name  # each experiment names its run folder


def test_default_is_the_paper_training_setting(base):
    validate(base)
    env, low, up = base.env, base.algorithm.lower, base.algorithm.upper
    assert (env.map_size, env.num_agents, env.obstacle_density) == (40, 8, 0.2)
    assert (env.fov, env.region_size, env.max_episode_steps) == (11, 10, 256)
    assert (low.optimizer, low.lr, low.critic_lr, low.rmsprop_alpha) == ("rmsprop", 1e-3, 1e-3, 0.99)
    assert (up.batch_size, up.n_steps, up.gamma) == (32, 2, 0.99)
    assert (base.model.encoder_channels, base.model.encoder_blocks) == (16, 2)
    assert base.meta_controller == "learned" and base.logger == "csv"


def test_paper_and_ablation_flags():
    paper = load_config(["+experiment=paper"])
    assert paper.eval_cases == 100 and list(paper.eval_scales) == [40, 80, 160, 240, 320, 400]
    expected = {"coma": "none", "coma_comm": "mean", "coma_comm_attention": "attention"}
    for name, comm in expected.items():
        for suffix, upper in (("", "learned"), ("_flat", "goal")):
            cfg = load_config([f"+experiment={name}{suffix}"])
            assert (cfg.model.comm, cfg.meta_controller) == (comm, upper)
            assert cfg.algorithm == paper.algorithm and cfg.env == paper.env
    # the documented override gives the same config as the _flat file, name aside
    flat = load_config(["+experiment=coma_comm_flat"])
    override = load_config(["+experiment=coma_comm", "meta_controller=goal"])
    assert config_to_dict(override) == dict(config_to_dict(flat), name="coma_comm")


def test_smoke_is_tiny_and_in_process():
    cfg = load_config(["+experiment=smoke"])
    assert cfg.num_workers == 0 and cfg.total_frames <= 1000 and cfg.device == "cpu"
    assert cfg.env.map_size <= 16 and cfg.env.num_agents <= 4
    assert cfg.algorithm.lower.frames_per_batch <= cfg.total_frames


def test_command_line_overrides_apply_on_top_of_the_experiment():
    cfg = load_config(["+experiment=smoke", "env.region_size=4", "model.comm=none"])
    assert (cfg.env.region_size, cfg.model.comm, cfg.env.map_size) == (4, "none", 16)


def test_region_sweep_declares_its_sweep():
    cfg = load_config(["+experiment=region_sweep"])  # one job of the sweep: the default size
    assert cfg.env.region_size == 10
    text = (conf_dir() / "experiment" / "region_sweep.yaml").read_text()
    assert "env.region_size: 6,8,10,12,14" in text
    assert "hydra/launcher=joblib" in text and "hydra/launcher=submitit_slurm" in text


@pytest.mark.parametrize(
    "override, words",
    [
        ("env.regon_size=3", ["regon_size", "EnvSchema"]),
        ("algorithm.lower.learning_rate=0.1", ["learning_rate", "LowerLevelSchema"]),
        ("loger=csv", ["loger"]),
        ("env.fov=eleven", ["eleven", "env.fov", "Integer"]),
        ("env.fov=1.5", ["1.5", "env.fov"]),
        ("hierarchy=false", ["hierarchy"]),  # the flat switch before meta_controller=goal
        ("eval_scales=[40,big]", ["big", "eval_scales"]),
    ],
)
def test_typos_and_wrong_types_fail_at_compose(override, words):
    with pytest.raises(ValueError) as info:
        load_config([override])
    for word in words:
        assert word in str(info.value)


def test_unknown_experiment_fails_clearly():
    with pytest.raises(ValueError) as info:
        load_config(["+experiment=nope"])
    assert "experiment/nope" in str(info.value) and "smoke" in str(info.value)  # lists what exists


def test_typo_inside_an_experiment_file_fails_at_compose(tmp_path):
    tree = tmp_path / "conf"
    shutil.copytree(conf_dir(), tree)
    (tree / "experiment" / "typo.yaml").write_text("# @package _global_\nenv:\n  regon_size: 3\n")
    with pytest.raises(ValueError, match="regon_size"):
        load_config(["+experiment=typo"], config_dir=tree)


def test_appended_unknown_key_is_caught_by_validate():
    cfg = load_config(["+env.regon_size=3"])  # `+` lets Hydra add a key even to a structured config
    with pytest.raises(ValueError, match=r"env\.regon_size \(unknown key\)"):
        validate(cfg)


@pytest.mark.parametrize(
    "key, value",
    [
        ("algorithm.lower.lr", 0.0),
        ("algorithm.lower.lr", -1e-3),
        ("algorithm.lower.critic_lr", 0.0),
        ("algorithm.upper.lr", -0.5),
        ("algorithm.upper.lr", float("nan")),
        ("env.region_size", 0),
        ("env.fov", 10),
        ("env.fov", 0),
        ("env.fov", -3),
        ("env.obstacle_density", 1.0),
        ("env.obstacle_density", -0.1),
        ("env.num_agents", 1281),  # 40x40 at density 0.2 has 1280 free cells
        ("algorithm.upper.batch_size", 0),
        ("algorithm.lower.frames_per_batch", 0),
        ("algorithm.lower.minibatch_size", 0),
        ("algorithm.upper.gamma", 0.0),
        ("algorithm.upper.gamma", 1.01),
        ("algorithm.lower.gamma", -0.5),
        ("logger", "mlflow"),
        ("device", "gpu"),
        ("num_workers", -1),
        ("total_frames", 0),
        ("algorithm.upper.per_beta", 1.5),
        ("algorithm.lower.target_update", "polyak"),
        ("env.reward_mode", "selfish"),
        ("resume", "/nonexistent/last.pt"),
        ("decision.occupied_penalty", -1.0),
        ("decision.temperature", 0.0),
    ],
)
def test_validate_rejects_naming_field_and_value(base, key, value):
    cfg = with_(base, **{key: value})
    with pytest.raises(ValueError) as info:
        validate(cfg)
    message = str(info.value)
    field_name = key.rsplit(".", 1)[-1]
    assert field_name in message
    assert repr(value) in message or str(value) in message
    validate(base)  # the fixture itself is untouched


def test_validate_cross_field_rules(base):
    cases = {
        "algorithm.lower.minibatch_size": with_(base, **{"algorithm.lower.minibatch_size": 4096}),
        "algorithm.upper.buffer_size": with_(base, **{"algorithm.upper.buffer_size": 16}),
        "algorithm.upper.eps_end": with_(
            base, **{"algorithm.upper.eps_end": 1.0, "algorithm.upper.eps_start": 0.5}
        ),
        "env.region_size": with_(base, **{"env.region_size": 40}),  # one region: nothing to decide above
    }
    for field_name, cfg in cases.items():
        with pytest.raises(ValueError, match=field_name.replace(".", r"\.")):
            validate(cfg)
    validate(with_(base, **{"env.region_size": 40, "meta_controller": "goal"}))  # fine without the hierarchy


def test_validate_lists_every_problem_at_once(base):
    cfg = with_(base, **{"algorithm.lower.lr": -1.0, "env.fov": 4, "logger": "nope"})
    with pytest.raises(ValueError) as info:
        validate(cfg)
    for part in ("algorithm.lower.lr = -1.0", "env.fov", "logger = 'nope'"):
        assert part in str(info.value)


def test_validate_checks_eval_scales_with_the_env_rules(base):
    with pytest.raises(ValueError, match=r"eval_scales\[1\]"):
        validate(with_(base, eval_scales=[40, 0]))


def test_validate_accepts_the_dataclass_itself():
    validate(TrainConfig())


def test_each_default_lives_in_the_schema_once():
    """One source of defaults: the env schema is EnvConfig + OptionsConfig (fields and defaults); the
    YAML tree sets no field but Table I's values for the 40x40 map where EnvConfig says null, so the
    composed default config is the schema's with those three."""
    env = {f.name: f.default for f in (*fields(EnvConfig), *fields(OptionsConfig))}
    schema = {f.name: f.default for f in fields(EnvSchema)}
    assert schema == env
    resolved = EnvConfig().resolve(None)  # the None defaults: Table I's values for the default map
    table = {"map_size": resolved.map_size[0], "num_agents": 8, "max_episode_steps": 256}
    assert (resolved.num_agents, resolved.max_episode_steps) == (8, 256)
    assert {name for name, default in env.items() if default is None} == set(table)
    for group in ("env/default", "algorithm/helsa", "model/default", "config"):
        yaml = OmegaConf.to_container(OmegaConf.load(conf_dir() / f"{group}.yaml"))
        values = {k: v for k, v in yaml.items() if k not in ("defaults", "hydra")}
        assert values == (table if group == "env/default" else {}), group
    composed = OmegaConf.to_container(load_config([]))
    expected = config_to_dict(TrainConfig())
    expected["env"].update(table)
    assert composed == expected


def test_env_kwargs_build_both_levels():
    import mapf_regions_env

    cfg = load_config(["+experiment=smoke"])
    env = mapf_regions_env.parallel_env(level="primitive", **env_kwargs(cfg))
    obs, _ = env.reset(seed=0)
    assert len(obs) == 4 and obs["agent_0"]["heuristic"].shape == (4, 11, 11)
    options = mapf_regions_env.parallel_env(level="options", **env_kwargs(cfg, level="options"))
    options.reset(seed=0)
    scale = env_kwargs(cfg, map_size=80)  # an evaluation scale: Table I agents and steps
    assert (scale["map_size"], scale["num_agents"], scale["max_episode_steps"]) == (80, None, None)
    assert EnvConfig(**scale).resolve(None).num_agents == 32
    flat = env_kwargs(with_(cfg, meta_controller="goal"), map_size=80)
    assert flat["region_size"] == 80  # one region: the goal vertex is every agent's subgoal
    with pytest.raises(ValueError, match="level"):
        env_kwargs(cfg, level="meta")


def test_flat_env_resets():
    import mapf_regions_env

    cfg = with_(load_config(["+experiment=smoke"]), meta_controller="goal")
    env = mapf_regions_env.parallel_env(**env_kwargs(cfg))
    _, infos = env.reset(seed=0)
    assert {info["subgoal_direction"] for info in infos.values()} == {0}


def test_config_dict_round_trip_is_type_checked():
    cfg = load_config(["+experiment=smoke"])
    data = config_to_dict(cfg)
    assert isinstance(data["env"], dict) and data["env"]["map_size"] == 16
    back = config_from_dict(data)
    assert back == cfg
    with pytest.raises(Exception, match="regon_size"):
        config_from_dict({**data, "env": {**data["env"], "regon_size": 3}})


def test_load_config_inside_a_running_hydra_app():
    from hydra import compose, initialize_config_dir
    from hydra.core.global_hydra import GlobalHydra

    with initialize_config_dir(config_dir=str(conf_dir()), version_base="1.3"):
        outer = compose(config_name="config", overrides=["seed=7"])
        inner = load_config(["+experiment=smoke"])
        assert GlobalHydra.instance().is_initialized()  # the app's Hydra is back
        assert compose(config_name="config").seed == 0
    assert (outer.seed, inner.name) == (7, "smoke")


def test_config_module_imports_neither_torch_nor_torchrl_configs():
    code = (
        "import sys, helsa_torchrl.config as c; c.validate(c.load_config(['+experiment=smoke'])); "
        "bad = [m for m in ('torch', 'torchrl', 'torchrl.trainers.algorithms.configs') if m in sys.modules]; "
        "assert not bad, bad"
    )
    subprocess.run([sys.executable, "-c", code], check=True, cwd=REPO, timeout=60)


def test_wheel_package_list_matches_the_source_tree():
    """pyproject lists packages explicitly (to map conf/ into helsa_torchrl.conf): keep it complete."""
    tomllib = pytest.importorskip("tomllib")
    from setuptools import find_namespace_packages

    setup = tomllib.loads((REPO / "pyproject.toml").read_text())["tool"]["setuptools"]
    assert setup["package-dir"] == {"": "src", "helsa_torchrl.conf": "conf"}
    listed = set(setup["packages"])
    assert listed == set(find_namespace_packages(str(REPO / "src"))) | {"helsa_torchrl.conf"}
    assert "**/*.yaml" in setup["package-data"]["helsa_torchrl.conf"]
