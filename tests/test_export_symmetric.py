"""A mirror-symmetric policy (``[agent] mirror_symmetric``) exported: ``policy.onnx`` computes
the symmetrised network, and the C evaluates the plain network twice (at the frames and at
their mirror image) with the same result, so the kit's stack holds one network's temporaries."""

from __future__ import annotations

import shutil
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch

from cdrloa import ENV_ID
from cdrloa.export import export
from cdrloa.export.c_policy import CPolicy
from cdrloa.export.onnx_graph import torch_q_values
from cdrloa.export.recording import record_episodes
from cdrloa.export.run import load_run
from cdrloa.policy.onnx_policy import OnnxPolicy

RUN = Path(__file__).resolve().parent / "data" / "runs" / "long-sonar-seed0"  # 32 beams, 5 m
Q_TOLERANCE = 1e-5  # of max(1, |Q|), as in test_export.py


def symmetric_copy(run: Path, out: Path) -> Path:
    """``run`` with ``[agent] mirror_symmetric = true``: the same weights, symmetrised."""
    out.mkdir()
    config = (run / "config.toml").read_text()
    assert config.count("[agent]\n") == 1
    (out / "config.toml").write_text(
        config.replace("[agent]\n", "[agent]\nmirror_symmetric = true\n")
    )
    shutil.copyfile(run / "summary.json", out / "summary.json")
    policy = torch.load(run / "policy.pt", weights_only=False)
    policy["config"]["mirror_symmetric"] = True
    torch.save(policy, out / "policy.pt")
    return out


@pytest.fixture(scope="module")
def exported(tmp_path_factory):
    run = symmetric_copy(RUN, tmp_path_factory.mktemp("runs") / "symmetric")
    return export(run, tmp_path_factory.mktemp("export"), fmu_versions=(2,))


@pytest.fixture(scope="module")
def observations(exported, vessel_fmu) -> np.ndarray:
    """Closed-loop observations of the symmetric policy itself, calm and disturbed."""
    env_settings = load_run(RUN).config.env
    parts = []
    for disturbance in (False, True):
        env = gym.make(
            ENV_ID, **{**env_settings, "disturbance": disturbance}, fmu_path=str(vessel_fmu)
        )
        policy = OnnxPolicy(exported.onnx_path)
        parts.append(record_episodes(env, policy, range(15)).all_observations())
        env.close()
    return np.concatenate(parts)


def _worst(q: np.ndarray, reference: np.ndarray) -> float:
    return float(np.max(np.abs(q - reference) / np.maximum(1.0, np.abs(reference))))


def test_the_onnx_policy_is_the_plain_networks_mean_over_a_situation_and_its_mirror(
    exported, observations
):
    assert len(observations) >= 300
    plain = load_run(RUN).agent
    mirror = plain.mirror
    mirrored = torch_q_values(plain.policy_net, mirror.observations(observations))
    expected = 0.5 * (
        torch_q_values(plain.policy_net, observations) + mirrored[:, list(mirror.action_order)]
    )
    q = OnnxPolicy(exported.onnx_path).q_values(observations)
    assert _worst(q, expected) <= Q_TOLERANCE
    # symmetric: the mirror image of every situation gets the mirrored action
    q_mirror = OnnxPolicy(exported.onnx_path).q_values(mirror.observations(observations))
    assert _worst(q_mirror[:, list(mirror.action_order)], q) <= Q_TOLERANCE
    # and it is not the plain policy: the mean overrules it somewhere
    assert np.any(q.argmax(axis=1) != torch_q_values(plain.policy_net, observations).argmax(axis=1))


def test_the_c_runtime_symmetrises_the_plain_network_as_the_onnx_policy_does(
    exported, observations, tmp_path
):
    c_dir = exported.c.directory
    header = (c_dir / "cdrloa_policy_config.h").read_text()
    assert "#define CDRLOA_POLICY_MIRROR 1" in header
    assert sorted(p.name for p in exported.out_dir.rglob("*.onnx")) == ["policy.onnx"]
    c = CPolicy.build(c_dir, exported.metadata, exported.c.sources, tmp_path)
    q = OnnxPolicy(exported.onnx_path).q_values(observations)
    c_q = np.empty_like(q)
    actions = np.empty(len(q), np.int64)
    for i, obs in enumerate(observations):
        actions[i] = c.evaluate(obs)
        c_q[i] = c.q_values
    assert _worst(c_q, q) <= Q_TOLERANCE
    top2 = np.sort(q, axis=1)[:, -2:]
    tie = (top2[:, 1] - top2[:, 0]) <= 2 * Q_TOLERANCE * np.maximum(1.0, np.abs(top2[:, 1]))
    assert np.all((actions == q.argmax(axis=1)) | tie)
    assert exported.fmus[2].is_file()


def test_a_plain_policys_c_does_not_symmetrise(tmp_path):
    plain = export(RUN, tmp_path / "plain", fmu_versions=())
    header = (plain.c.directory / "cdrloa_policy_config.h").read_text()
    assert "#define CDRLOA_POLICY_MIRROR 0" in header
    assert "CDRLOA_POLICY_MIRROR_FEATURES" not in header


@pytest.mark.parametrize("members", [("symmetric", "symmetric"), ("symmetric", "plain")])
def test_an_ensemble_with_symmetric_members_exports_c_that_gives_what_onnxruntime_gives(
    members, tmp_path
):
    """All members symmetric: the C is the plain members' mean, symmetrised by the runtime (the
    mean of symmetrised networks is the symmetrised mean). Mixed: the C is the graph itself."""
    seed1 = RUN.parent / "long-sonar-seed1"
    runs = [
        symmetric_copy(run, tmp_path / f"member{i}") if kind == "symmetric" else run
        for i, (run, kind) in enumerate(zip((RUN, seed1), members, strict=True))
    ]
    result = export(runs, tmp_path / "export", fmu_versions=())
    header = (result.c.directory / "cdrloa_policy_config.h").read_text()
    assert f"#define CDRLOA_POLICY_MIRROR {int(len(set(members)) == 1)}" in header
    obs = np.random.default_rng(3).normal(size=(200, 4, 40)).astype(np.float32)
    obs[..., 8:] = np.abs(obs[..., 8:]) % 1.0  # beam ranges as fractions of the sonar range
    q = OnnxPolicy(result.onnx_path).q_values(obs)
    c = CPolicy.build(result.c.directory, result.metadata, result.c.sources, tmp_path)
    c_q = np.array([(c.evaluate(o), c.q_values.copy())[1] for o in obs])
    assert _worst(c_q, q) <= Q_TOLERANCE
