"""``cdrloa validate --pil qemu-m4 --policy-dir DIR``: the exported C on the emulated
Cortex-M4F (a real qemu-system-arm, the kit's PIL image) closed with the vessel FMU flies the
episodes of ``--policy DIR/policy.onnx`` (onnxruntime) step for step; a target that alters one
action is caught; the report carries the instructions per control step."""

from __future__ import annotations

import json
import shutil
from pathlib import Path

import numpy as np
import pytest

from cdrloa.cli import main as cli_main
from cdrloa.export import export
from cdrloa.export.pil import INSTRUCTIONS_RESOLUTION
from cdrloa.validate.command import validate

RUNS_DIR = Path(__file__).resolve().parent / "data" / "runs"  # tests/data/make_fixtures.py
RUNS = {"paper": RUNS_DIR / "paper", "relative": RUNS_DIR / "relative"}
MISSING = next(
    (t for t in ("arm-none-eabi-gcc", "qemu-system-arm", "make") if shutil.which(t) is None), None
)
needs_cross = pytest.mark.skipif(
    MISSING is not None,
    reason=f"{MISSING} not found; install the cross toolchain and QEMU with "
    "`make embedded-toolchain` (Debian/Ubuntu, as root)",
)
pytestmark = [pytest.mark.usefixtures("library_fmu"), pytest.mark.slow]
EPISODES = 50


@pytest.fixture(scope="module")
def exported(tmp_path_factory) -> dict[str, Path]:
    base = tmp_path_factory.mktemp("pil-export")
    return {mode: export(run, base / mode, fmu_versions=()).out_dir for mode, run in RUNS.items()}


def _bits(x) -> np.ndarray:
    return np.ascontiguousarray(x, dtype=np.float64).view(np.uint64)


def _differences(ours, theirs) -> list[tuple[int, int, int, int]]:
    """(run, episode, step, PIL action) wherever the PIL run's actions differ."""
    out = []
    for r, (a, b) in enumerate(zip(ours.results, theirs.results, strict=True)):
        for e, (ta, tb) in enumerate(zip(a.traces, b.traces, strict=True)):
            out += [
                (r, e, int(t), int(ta.actions[t])) for t in np.flatnonzero(ta.actions != tb.actions)
            ]
    return out


@needs_cross
@pytest.mark.parametrize("mode", sorted(RUNS))
def test_pil_episodes_are_the_onnxruntime_episodes(exported, vessel_fmu, mode, tmp_path):
    """>= 50 episodes per observation mode (the delay family too in relative mode, so the
    target's commands go through LoopTiming): same actions, bit-identical commands and
    states, same metrics; the report gives the instructions per control step."""
    settings = dict(
        fmu=vessel_fmu,
        scenarios=f"random:{EPISODES}:{31 if mode == 'paper' else 32}",
        disturbance="0.5",
        families=("delay",) if mode == "relative" else (),
        figures=False,
    )
    folder = exported[mode]
    pil = validate(pil="qemu-m4", policy_dir=folder, report=tmp_path / "pil", **settings)
    onnx = validate(policy=folder / "policy.onnx", **settings)
    assert sum(len(r.traces) for r in pil.results) >= EPISODES
    assert _differences(pil, onnx) == []
    for a, b in zip(pil.results, onnx.results, strict=True):
        for ta, tb in zip(a.traces, b.traces, strict=True):
            np.testing.assert_array_equal(_bits(ta.taus), _bits(tb.taus))
            np.testing.assert_array_equal(_bits(ta.states), _bits(tb.states))
            assert ta.instructions is not None and tb.instructions is None
        assert a.summary == b.summary
    actions = np.concatenate([t.actions for t in pil.results[0].traces])
    assert len(np.unique(actions)) >= 3  # the episodes exercise the policy
    stats = pil.info.instructions
    assert stats["steps"] == sum(t.actions.size for r in pil.results for t in r.traces)
    assert 10_000 < stats["min"] <= stats["median"] <= stats["max"] < 2_000_000
    report = (tmp_path / "pil" / "report.md").read_text()
    assert "Cost on the target" in report and "estimate" in report
    assert "not cycle-accurate" in report and "168 MHz" in report
    summary = json.loads((tmp_path / "pil" / "summary.json").read_text())
    assert summary["instructions_per_step"]["median"] == stats["median"]
    print(
        f"{mode}: instructions per step min {stats['min']} median {stats['median']:.0f} "
        f"max {stats['max']}"
    )


@needs_cross
def test_an_action_altered_on_the_target_is_caught(exported, vessel_fmu):
    """The image's test hook reports another action for the 7th step record of the session
    (lane 6's first step): exactly that action differs from onnxruntime's."""
    settings = dict(fmu=vessel_fmu, scenarios="random:8:33", figures=False)
    folder = exported["relative"]
    flipped = validate(
        pil="qemu-m4",
        policy_dir=folder,
        pil_test_cflags="-DCDRLOA_PIL_TEST_FLIP_STEP=7",
        **settings,
    )
    onnx = validate(policy=folder / "policy.onnx", **settings)
    differences = _differences(flipped, onnx)
    assert len(differences) == 1 and differences[0][:3] == (0, 6, 0), differences
    # and without the hook, the same episodes agree
    clean = validate(pil="qemu-m4", policy_dir=folder, **settings)
    assert _differences(clean, onnx) == []


@needs_cross
def test_cli_pil_validation_and_its_bad_inputs(exported, vessel_fmu, tmp_path, capsys):
    base = ["validate", "--fmu", str(vessel_fmu), "--scenarios", "random:3", "--quiet"]
    folder = exported["paper"]
    report = tmp_path / "report"
    args = [*base, "--pil", "qemu-m4", "--policy-dir", str(folder), "--report", str(report)]
    assert cli_main(args) == 0
    out = capsys.readouterr().out
    assert "target instructions per control step" in out and "not judged" in out
    assert (report / "report.md").is_file()
    for bad in (
        [*base, "--pil", "qemu-m4", "--policy-dir", str(tmp_path / "nowhere")],
        [*base, "--policy-dir", str(folder)],  # no --pil
        [*base, "--pil", "qemu-m4", "--policy-dir", str(RUNS["paper"])],  # a run, not an export
    ):
        assert cli_main(bad) == 2, bad
        err = capsys.readouterr().err.strip()
        assert len(err.splitlines()) == 1 and "--p" in err, err


@needs_cross
def test_pil_on_worker_processes_is_the_one_process_run(exported, vessel_fmu):
    """``--workers 2``: each worker builds its image and keeps its own QEMU; the episodes
    (sensor noise seeded by the episode index) are the same, the instruction counts within one
    tick."""
    settings = dict(
        pil="qemu-m4",
        policy_dir=exported["relative"],
        fmu=vessel_fmu,
        scenarios="random:12:34",
        families=("noise",),
        figures=False,
    )
    one = validate(**settings)
    two = validate(workers=2, chunk_episodes=16, **settings)
    assert two.info.workers == 2
    for a, b in zip(one.results, two.results, strict=True):
        for ta, tb in zip(a.traces, b.traces, strict=True):
            assert np.array_equal(ta.actions, tb.actions)
            assert np.array_equal(_bits(ta.states), _bits(tb.states))
            # counted in SysTick ticks of 40 instructions: where the call falls within a tick
            # depends on the session's history, so a count may differ by one tick
            gap = np.abs(ta.instructions - tb.instructions)
            assert gap.max() <= INSTRUCTIONS_RESOLUTION
    assert abs(one.info.instructions["median"] - two.info.instructions["median"]) <= 40


@needs_cross
def test_a_fault_on_the_target_fails_the_validation_with_one_line(exported, vessel_fmu, capsys):
    """A HardFault on the target (the image's test hook, at its 3rd step record) is a failed
    validation (exit 1, PilRunError), one line naming the fault; QEMU does not linger."""
    from cdrloa.validate.pil import PilRunError

    with pytest.raises(PilRunError) as caught:
        validate(
            pil="qemu-m4",
            policy_dir=exported["paper"],
            fmu=vessel_fmu,
            scenarios="random:4:35",
            figures=False,
            pil_test_cflags="-DCDRLOA_PIL_TEST_FAULT_STEP=3",
        )
    message = str(caught.value)
    assert len(message.splitlines()) == 1 and "fault" in message.lower(), message
