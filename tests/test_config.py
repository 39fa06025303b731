"""Run configuration: every bad value is refused up front with the file, key and value named,
and the CLI turns that into exit status 2 and one line, not a traceback."""

from __future__ import annotations

import pytest

from cdrloa.cli import main
from cdrloa.training.config import ConfigError, TrainConfig, load_config


def write(tmp_path, text: str):
    path = tmp_path / "run.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    "text, match",
    [
        ("agent = 5\n", r"agent = 5 must be a table"),
        ("env = 5\n", r"env = 5 must be a table"),
        ('agent = "fast"\n', r"agent = 'fast' must be a table"),
        ("env = [1, 2]\n", r"env = \[1, 2\] must be a table"),
        ("eval_seeds = [-1]\n", r"eval_seeds = \[-1\] must be a non-empty list of integers >= 0"),
        ("eval_seeds = [true]\n", r"eval_seeds = \[True\]"),
        ("eval_seeds = 3\n", r"eval_seeds = 3"),
        ('name = "../../x"\n', r"name = '\.\./\.\./x' must not contain"),
        ('name = "a/b"\n', r"name = 'a/b' must not contain"),
        ('name = "a\\\\b"\n', r"name = 'a\\\\b' must not contain"),
        ('name = ".."\n', r"name = '\.\.' must not contain"),
        ('name = ""\n', r"name = '' must be a non-empty string"),
        ("[env]\nreward_weights = 5\n", r"env\.reward_weights = 5 must be a table"),
        ("name = 5\n", r"name = 5 must be a non-empty string"),
        ("seed = -1\n", r"seed = -1 must be a non-negative integer"),
        (
            "[agent]\nmirror_augment = true\n",
            r"agent\.mirror_augment = true .* needs env\.obs_mode = 'relative', not 'paper'",
        ),
        (
            "[agent]\nmirror_symmetric = true\n",
            r"agent\.mirror_symmetric = true .* needs env\.obs_mode = 'relative', not 'paper'",
        ),
    ],
)
def test_bad_config_files_name_the_file_and_the_field(tmp_path, text, match):
    path = write(tmp_path, text)
    with pytest.raises(ConfigError, match=match) as info:
        load_config(path)
    assert str(path) in str(info.value)


def test_good_names_and_seeds_still_pass():
    TrainConfig(name="paper-end_v2.1", eval_seeds=[0, 10_000, 2**40])


@pytest.mark.parametrize(
    "text, match",
    [
        ("agent = 5\n", "agent = 5 must be a table"),
        ("env = 5\n", "env = 5 must be a table"),
        ("eval_seeds = [-1]\n", "eval_seeds = [-1]"),
        ('name = "../../x"\n', "name = '../../x'"),
    ],
)
def test_cli_refuses_bad_configs_with_exit_2(tmp_path, capsys, text, match):
    path = write(tmp_path, "episodes = 1\n" + text)  # quick, should it be accepted
    out = tmp_path / "out"
    assert main(["train", "--config", str(path), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("cdrloa train: error: ") and match in err and str(path) in err
    assert "Traceback" not in err
    assert not (out / "metrics.csv").exists()  # refused before anything was written


def test_cli_default_out_cannot_escape_runs(tmp_path, capsys, monkeypatch):
    monkeypatch.chdir(tmp_path)
    path = write(tmp_path, 'name = "../../escaped"\nepisodes = 1\n')
    assert main(["train", "--config", str(path), "--quiet"]) == 2
    assert "must not contain" in capsys.readouterr().err
    assert not any(tmp_path.parent.parent.glob("escaped*"))


@pytest.mark.parametrize("flag, value", [("--seeds", "0"), ("--seeds", "-2"), ("--learners", "0")])
def test_reproduce_refuses_fewer_than_one_seed_or_learner(tmp_path, capsys, flag, value):
    out = tmp_path / "repro"
    assert main(["reproduce", flag, value, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert f"{flag} = {value} must be at least 1" in err and "Traceback" not in err
    assert not out.exists()


def test_seeds_beyond_torch_range_are_refused_up_front():
    with pytest.raises(ConfigError, match=r"seed = 9223372036854775808 must be .* below 2\*\*63"):
        TrainConfig(seed=2**63)
    TrainConfig(seed=2**63 - 1)


@pytest.mark.parametrize(
    "env, match", [('max_steps = "x"', "max_steps = 'x'"), ("reward = 5", "reward = 5")]
)
def test_cli_refuses_bad_env_settings_with_exit_2_before_writing(tmp_path, capsys, env, match):
    path = write(tmp_path, f"episodes = 1\n[env]\n{env}\n")
    out = tmp_path / "out"
    assert main(["train", "--config", str(path), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err
    assert err.startswith("cdrloa train: error: [env] settings: ") and match in err
    assert not (out / "config.toml").exists()


@pytest.mark.parametrize(
    "agent, match",
    [
        ({"batch_size": 1.5}, r"agent\.batch_size = 1\.5 must be an integer"),
        ({"n_step": True}, r"agent\.n_step = True must be an integer"),
        ({"conv_channels": [[1]]}, r"agent\.conv_channels = \[\[1\]\] must be a list of integers"),
        ({"kernel_sizes": 3}, r"agent\.kernel_sizes = 3 must be a list of integers"),
    ],
)
def test_agent_values_of_the_wrong_type_are_refused(agent, match):
    with pytest.raises(ConfigError, match=match):
        TrainConfig(agent=agent)


def test_the_env_defaults_are_the_envs_signature():
    """``resolved`` writes the [env] defaults from ENV_DEFAULTS (importing no gymnasium): they
    must be VesselAvoidEnv's own keyword defaults, in its order."""
    import inspect

    from cdrloa.env import VesselAvoidEnv
    from cdrloa.training.config import ENV_DEFAULTS

    signature = inspect.signature(VesselAvoidEnv.__init__).parameters
    env = {
        k: p.default for k, p in signature.items() if k not in ("self", "fmu_path", "render_mode")
    }
    assert list(env) == list(ENV_DEFAULTS) and env == ENV_DEFAULTS
