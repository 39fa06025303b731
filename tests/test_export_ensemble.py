"""`cdrloa export RUN RUN ...`: the Q-mean ensemble of several runs as one policy.onnx, its C
and its controller FMU, held to the mean of the members' own torch Q-values on observations
recorded in closed loop; members that observe or act differently are refused."""

from __future__ import annotations

import dataclasses
import hashlib
import json
from pathlib import Path

import gymnasium as gym
import numpy as np
import onnx
import pytest

from cdrloa import ENV_ID  # importing cdrloa registers the environment
from cdrloa.cli import main as cli_main
from cdrloa.export import ExportError, export
from cdrloa.export.c_policy import CPolicy
from cdrloa.export.metadata import metadata_for
from cdrloa.export.onnx_graph import torch_q_values
from cdrloa.export.recording import record_episodes
from cdrloa.export.run import load_run
from cdrloa.policy.metadata import PolicyMetadata
from cdrloa.policy.onnx_policy import OnnxPolicy

RUNS_DIR = Path(__file__).resolve().parent / "data" / "runs"  # tests/data/make_fixtures.py
SEED0, SEED1 = RUNS_DIR / "long-sonar-seed0", RUNS_DIR / "long-sonar-seed1"  # 32 beams, 5 m
# two runs' kept policies and one run's last policy
MEMBERS = [SEED0, SEED1, SEED0 / "last_policy.pt"]
POLICY_FILES = [SEED0 / "policy.pt", SEED1 / "policy.pt", MEMBERS[2]]
PAPER_RUN = RUNS_DIR / "paper"
GENERALISE_RUN = RUNS_DIR / "relative"  # 16 beams reaching 3 m
# relative to max(1, |Q|), as in test_export.py: float32 sums in other orders (the C against
# onnxruntime, measured by benchmarks/c_vs_onnxruntime.py: 5.9e-6 at worst, for 12 members)
Q_TOLERANCE = 1e-5


@pytest.fixture(scope="module")
def ensemble(tmp_path_factory):
    return export(MEMBERS, tmp_path_factory.mktemp("ensemble"), fmu_versions=(2,))


@pytest.fixture(scope="module")
def observations(ensemble, vessel_fmu) -> np.ndarray:
    """Closed-loop observations of the ensemble itself on random layouts, calm and disturbed."""
    config = load_run(MEMBERS[0]).config
    parts = []
    for disturbance in (False, True):
        env = gym.make(
            ENV_ID, **{**config.env, "disturbance": disturbance}, fmu_path=str(vessel_fmu)
        )
        parts.append(
            record_episodes(env, OnnxPolicy(ensemble.onnx_path), range(20)).all_observations()
        )
        env.close()
    return np.concatenate(parts)


def _members_mean(obs: np.ndarray) -> np.ndarray:
    nets = [load_run(run).agent.policy_net for run in MEMBERS]
    return np.mean([torch_q_values(net, obs) for net in nets], axis=0)


def _worst(q: np.ndarray, reference: np.ndarray) -> float:
    return float(np.max(np.abs(q - reference) / np.maximum(1.0, np.abs(reference))))


def test_onnxruntime_gives_the_mean_of_the_members_q_values(ensemble, observations):
    assert len(observations) >= 500
    reference = _members_mean(observations)
    q = OnnxPolicy(ensemble.onnx_path).q_values(observations)
    assert _worst(q, reference) <= Q_TOLERANCE
    # and the mean is a policy of its own: it overrules a member somewhere
    alone = torch_q_values(load_run(MEMBERS[0]).agent.policy_net, observations)
    assert np.any(alone.argmax(axis=1) != q.argmax(axis=1))


def test_generated_c_gives_what_onnxruntime_gives(ensemble, observations, tmp_path):
    c = CPolicy.build(ensemble.c.directory, ensemble.metadata, ensemble.c.sources, tmp_path)
    q = OnnxPolicy(ensemble.onnx_path).q_values(observations)
    c_q = np.empty_like(q)
    for i, o in enumerate(observations):
        c.evaluate(o)
        c_q[i] = c.q_values
    assert ensemble.c.verify_ok
    assert _worst(c_q, q) <= Q_TOLERANCE


def test_the_ensemble_carries_the_members_contract_and_names_them(ensemble):
    props = {p.key: p.value for p in onnx.load(ensemble.onnx_path).metadata_props}
    read = PolicyMetadata.from_props(props)
    member = metadata_for(load_run(MEMBERS[0]))
    assert read == ensemble.metadata
    assert read.run_name == (
        "Q-mean ensemble of 3: generalise-long-sonar seed 0, "
        "generalise-long-sonar seed 1, "
        "generalise-long-sonar seed 0 (last_policy.pt)"
    )
    hashes = "\n".join(load_run(run).config_sha256 for run in MEMBERS)
    assert read.config_sha256 == hashlib.sha256(hashes.encode()).hexdigest()
    assert read.n_beams == 32 and read.sonar_range == 5.0
    assert (read.features, read.sensors, read.actions) == (
        member.features,
        member.sensors,
        member.actions,
    )
    manifest = json.loads((ensemble.out_dir / "export.json").read_text())
    assert [(m["run"], m["policy"]) for m in manifest["members"]] == [
        (str(f.parent), f.name) for f in POLICY_FILES
    ]
    for entry, policy in zip(manifest["members"], POLICY_FILES, strict=True):
        assert entry["policy_sha256"] == hashlib.sha256(policy.read_bytes()).hexdigest()
    assert manifest["fmus"] == {"2": "Controller.fmu"}


def test_the_controller_fmu_of_the_ensemble_flies_as_its_onnx_does(ensemble, vessel_fmu):
    """Controller.fmu co-simulated (with Sensors.fmu) and policy.onnx in our master, on the same
    disturbed layouts: the same actions and states."""
    from cdrloa.validate.command import validate

    common = dict(fmu=vessel_fmu, scenarios="certified:5", disturbance="on")
    onnx_run = validate(policy=ensemble.onnx_path, **common).results
    fmu_run = validate(controller_fmu=ensemble.fmus[2], **common).results
    for got, want in zip(fmu_run, onnx_run, strict=True):
        for a, b in zip(got.traces, want.traces, strict=True):
            assert np.array_equal(a.actions, b.actions)
            assert np.max(np.abs(a.states - b.states)) <= 1e-9
        assert got.summary == want.summary


def test_members_that_observe_differently_are_refused_with_each_difference(tmp_path):
    with pytest.raises(ExportError, match=r"cannot join an ensemble.*n_beams: 32 in .*16 in"):
        export([MEMBERS[0], GENERALISE_RUN], tmp_path / "a", c_code=False, fmu_versions=())
    with pytest.raises(ExportError, match=r"obs_mode: 'relative' in .*'paper' in"):
        export([MEMBERS[0], PAPER_RUN], tmp_path / "b", c_code=False, fmu_versions=())
    assert not (tmp_path / "a" / "policy.onnx").exists()


def test_a_policy_listed_twice_a_missing_one_or_no_run_is_refused(tmp_path):
    with pytest.raises(ExportError, match="policy.pt is listed twice"):  # the run's kept policy
        export([MEMBERS[0], POLICY_FILES[0]], tmp_path / "o", c_code=False, fmu_versions=())
    with pytest.raises(ExportError, match="best_policy.pt: no such policy file"):
        export([MEMBERS[0], SEED1 / "best_policy.pt"], tmp_path / "o")
    with pytest.raises(ExportError, match="no run directory given"):
        export([], tmp_path / "o", c_code=False, fmu_versions=())


def test_cli_exports_an_ensemble_of_several_runs(tmp_path, capsys):
    argv = ["export", *map(str, MEMBERS), "--out", str(tmp_path / "o"), "--no-c"]
    assert cli_main(argv) == 0
    assert "Q-mean ensemble of 3" in capsys.readouterr().out
    argv = ["export", str(MEMBERS[0]), str(PAPER_RUN), "--out", str(tmp_path / "p"), "--no-c"]
    assert cli_main(argv) == 2
    assert "cannot join an ensemble" in capsys.readouterr().err


def test_validate_takes_a_runs_policy_file_as_its_torch_policy(tmp_path, vessel_fmu):
    """`--run RUN/last_policy.pt`: that policy with the run's config, not the kept one."""
    from cdrloa.validate.command import validate

    common = dict(fmu=vessel_fmu, scenarios="certified:5", figures=False)
    last = validate(run=MEMBERS[2], report=tmp_path / "last", **common).results[0]
    kept = validate(run=MEMBERS[0], **common).results[0]
    assert "last_policy.pt" in (tmp_path / "last" / "report.md").read_text()
    assert any(
        not np.array_equal(a.actions, b.actions)
        for a, b in zip(last.traces, kept.traces, strict=True)
    )


def test_a_single_policy_file_exports_alone_and_says_which(tmp_path):
    result = export(MEMBERS[2], tmp_path / "o", c_code=False, fmu_versions=())
    assert result.metadata.run_name == "generalise-long-sonar (last_policy.pt)"
    assert result.metadata.config_sha256 == load_run(MEMBERS[0]).config_sha256
    kept = metadata_for(load_run(MEMBERS[0]))
    assert result.metadata == dataclasses.replace(kept, run_name=result.metadata.run_name)
