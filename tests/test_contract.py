"""The policy contract (``cdrloa.policy/2``, ``docs/contract.md``): the JSON Schema ships in the
package, ``cdrloa export`` writes metadata that keeps it (checked with ``jsonschema`` directly,
not through cdrloa's own reader), and ``cdrloa validate`` refuses a policy whose metadata breaks
it or does not describe its network - exit status 2, one line naming the field."""

from __future__ import annotations

import dataclasses
import json
import shutil
import tomllib
from importlib import resources
from pathlib import Path

import jsonschema
import numpy as np
import onnx
import pytest
from onnx import numpy_helper

from cdrloa.cli import main as cli_main
from cdrloa.export import export
from cdrloa.export.metadata import check_metadata
from cdrloa.policy import contract
from cdrloa.policy.onnx_policy import OnnxPolicy, PolicyFileError

REPO = Path(__file__).resolve().parents[1]
RUNS_DIR = Path(__file__).resolve().parent / "data" / "runs"
RUNS = {"paper": RUNS_DIR / "paper", "relative": RUNS_DIR / "relative"}
SCHEMA = REPO / "cdrloa" / "policy" / "schema" / "policy-metadata.schema.json"


def _document(onnx_path: Path) -> dict:
    """The metadata as the schema sees it, decoded with the standard json module alone."""
    props = {p.key: p.value for p in onnx.load(onnx_path).metadata_props}
    return {k: json.loads(v) for k, v in props.items()}


def test_the_schema_is_versioned_and_ships_as_package_data():
    schema = json.loads(SCHEMA.read_text())
    jsonschema.Draft202012Validator.check_schema(schema)
    assert contract.FORMAT == "cdrloa.policy/2"
    assert schema["$id"].endswith(":2") and contract.FORMAT in schema["title"]
    assert schema["properties"]["cdrloa.format"]["const"] == contract.FORMAT
    # the installed package reads it as a resource, and the wheel/sdist build includes it
    shipped = resources.files("cdrloa.policy").joinpath(contract.SCHEMA_RESOURCE)
    assert json.loads(shipped.read_text()) == schema == contract.schema()
    pyproject = tomllib.loads((REPO / "pyproject.toml").read_text())
    assert "schema/*.json" in pyproject["tool"]["setuptools"]["package-data"]["cdrloa.policy"]
    assert "recursive-include cdrloa/policy/schema *.json" in (REPO / "MANIFEST.in").read_text()
    # every field the schema requires has a unit (numbers) or is not a number
    for name in contract.UNITS:
        assert f"cdrloa.{name}" in schema["required"], name


@pytest.mark.parametrize("mode", ["paper", "relative"])
def test_exported_metadata_keeps_the_schema_and_states_everything(onnx_exports, mode):
    document = _document(onnx_exports[mode].onnx_path)
    jsonschema.validate(document, json.loads(SCHEMA.read_text()))
    assert document["cdrloa.format"] == "cdrloa.policy/2"
    assert document["cdrloa.obs_mode"] == mode
    assert document["cdrloa.episode_steps"] == 50
    assert document["cdrloa.goal_tolerance"] > 0
    for key in ("actuation_delay", "sensor_latency", "disturbance_gain"):
        low, high = document[f"cdrloa.{key}"]
        assert 0 <= low <= high
    sensors = [d["name"] for d in document["cdrloa.sensor_definitions"]]
    assert sensors == document["cdrloa.sensors"]
    assert all(d["unit"] and d["definition"] for d in document["cdrloa.sensor_definitions"])
    features = [d["name"] for d in document["cdrloa.feature_definitions"]]
    assert features == document["cdrloa.features"]
    assert all(d["formula"] for d in document["cdrloa.feature_definitions"])
    # the network's own record of what it was trained with, in the graph
    graph = {p.key: p.value for p in onnx.load(onnx_exports[mode].onnx_path).graph.metadata_props}
    record = json.loads(graph[contract.TRAINED_KEY])
    assert record == {k: document[f"cdrloa.{k}"] for k in contract.TRAINED_FIELDS}


def test_export_checks_its_own_metadata(onnx_exports):
    metadata = onnx_exports["paper"].metadata
    assert check_metadata(metadata) is metadata
    for change, field in (
        ({"episode_steps": 0}, "cdrloa.episode_steps"),
        ({"goal_tolerance": -1.0}, "cdrloa.goal_tolerance"),
        ({"actuation_delay": (0.2, 0.1)}, "cdrloa.actuation_delay"),
        ({"sensors": ("sigma",)}, "cdrloa.sensors"),
    ):
        with pytest.raises(RuntimeError, match=f"bug: .*{field}"):
            check_metadata(dataclasses.replace(metadata, **change))


def _edited(source: Path, out: Path, **values: str) -> Path:
    model = onnx.load(source)
    for prop in model.metadata_props:
        if prop.key in values:
            prop.value = values[prop.key]
    onnx.save(model, out)
    return out


def _validate(policy: Path, vessel_fmu: Path, capsys) -> tuple[int, str]:
    args = ["validate", "--policy", str(policy), "--fmu", str(vessel_fmu)]
    code = cli_main([*args, "--scenarios", "paper", "--quiet", "--no-figures"])
    return code, capsys.readouterr().err


EDITS = {  # (mode, metadata key -> edited JSON text, the field the refusal names)
    "actions-1e308": (
        "paper",
        {"cdrloa.actions": "[[1e308, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]]"},
        "cdrloa.actions",
    ),
    "actions-infinite": (
        "paper",
        {"cdrloa.actions": "[[1e999, 1.0], [1.0, -1.0], [-1.0, 1.0], [-1.0, -1.0]]"},
        "cdrloa.actions",
    ),
    "actions-three-rows": (
        "paper",
        {"cdrloa.actions": "[[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0]]"},
        "cdrloa.actions",
    ),
    "sensors-sigma-only": ("paper", {"cdrloa.sensors": '["sigma"]'}, "cdrloa.sensors"),
    "sonar_range": ("paper", {"cdrloa.sonar_range": "99.0"}, "cdrloa.sonar_range"),
    "sonar_range-relative": ("relative", {"cdrloa.sonar_range": "1.5"}, "cdrloa.sonar_range"),
    "obs_mode": ("paper", {"cdrloa.obs_mode": '"relative"'}, "cdrloa.obs_mode"),
    "obs_mode-unknown": ("paper", {"cdrloa.obs_mode": '"lidar"'}, "cdrloa.obs_mode"),
    "format": ("paper", {"cdrloa.format": '"cdrloa.policy/1"'}, "cdrloa.format"),
    "control_interval": ("paper", {"cdrloa.control_interval": "0.25"}, "cdrloa.control_interval"),
    "thrust_range": ("relative", {"cdrloa.thrust_range": "[-10.0, 20.0]"}, "cdrloa.thrust_range"),
    "episode_steps": ("relative", {"cdrloa.episode_steps": "0"}, "cdrloa.episode_steps"),
    "units": ("paper", {"cdrloa.units": '{"frames": "1"}'}, "cdrloa.units"),
    "beam_angles": (
        "relative",
        {"cdrloa.beam_angles": json.dumps([0.1 * k for k in range(16)])},
        "cdrloa.beam_angles",
    ),
    "not-json": ("paper", {"cdrloa.frames": "four"}, "cdrloa.frames"),
    "nan": ("paper", {"cdrloa.delta_thrust": "NaN"}, "cdrloa.delta_thrust"),
}


@pytest.mark.parametrize("case", EDITS, ids=list(EDITS))
def test_validate_refuses_edited_metadata_naming_the_field(
    onnx_exports, vessel_fmu, tmp_path, capsys, case
):
    mode, values, field = EDITS[case]
    policy = _edited(onnx_exports[mode].onnx_path, tmp_path / "edited.onnx", **values)
    code, err = _validate(policy, vessel_fmu, capsys)
    assert code == 2, err
    assert err.count("\n") == 1 and err.startswith("cdrloa validate: error: "), err
    assert field in err, err


def test_the_obs_mode_edited_with_every_field_consistent_is_refused(
    onnx_exports, vessel_fmu, tmp_path
):
    """A relative-mode document complete and consistent (it passes the schema) on a paper-mode
    network: the network's own record names the field."""
    relative = {
        p.key: p.value for p in onnx.load(onnx_exports["relative"].onnx_path).metadata_props
    }
    model = onnx.load(onnx_exports["paper"].onnx_path)
    for prop in model.metadata_props:
        prop.value = relative.get(prop.key, prop.value)
    onnx.save(model, tmp_path / "swapped.onnx")
    with pytest.raises(PolicyFileError, match="metadata cdrloa.obs_mode = .relative. but the net"):
        OnnxPolicy(tmp_path / "swapped.onnx")


def test_a_network_without_its_record_is_refused(onnx_exports, tmp_path):
    model = onnx.load(onnx_exports["paper"].onnx_path)
    del model.graph.metadata_props[:]
    onnx.save(model, tmp_path / "bare-graph.onnx")
    with pytest.raises(PolicyFileError, match=f"no {contract.TRAINED_KEY} record"):
        OnnxPolicy(tmp_path / "bare-graph.onnx")


def test_validate_refuses_a_network_with_nan_q_values(onnx_exports, vessel_fmu, tmp_path, capsys):
    model = onnx.load(onnx_exports["paper"].onnx_path)
    for init in model.graph.initializer:
        if init.name == "obs_scale":  # every Q-value NaN, whatever the observation
            nan = np.full_like(numpy_helper.to_array(init), np.nan)
            init.CopyFrom(numpy_helper.from_array(nan, init.name))
    onnx.save(model, tmp_path / "nan.onnx")
    code, err = _validate(tmp_path / "nan.onnx", vessel_fmu, capsys)
    assert code == 2, err
    assert err.count("\n") == 1 and "Q-values are not finite (NaN)" in err, err


def test_validate_accepts_the_unedited_policies(onnx_exports, vessel_fmu, capsys):
    for mode in RUNS:
        code, err = _validate(onnx_exports[mode].onnx_path, vessel_fmu, capsys)
        assert code == 0, err


@pytest.fixture(scope="module")
def controller_fmu(tmp_path_factory) -> Path:
    return export(
        RUNS["relative"], tmp_path_factory.mktemp("contract-fmu"), fmu_versions=(2,)
    ).fmus[2]


def _edited_fmu(source: Path, out: Path, key: str, value) -> Path:
    import zipfile

    with zipfile.ZipFile(source) as src, zipfile.ZipFile(out, "w", zipfile.ZIP_DEFLATED) as dst:
        for item in src.infolist():
            data = src.read(item.filename)
            if item.filename == "resources/cdrloa_policy.json":
                props = json.loads(data)
                props[key] = json.dumps(value)
                data = json.dumps(props, indent=1).encode()
            dst.writestr(item, data)
    return out


@pytest.mark.parametrize(
    ("key", "value"),
    [("cdrloa.sonar_range", 4.0), ("cdrloa.delta_thrust", 2.5), ("cdrloa.control_interval", 0.25)],
)
def test_validate_refuses_a_controller_fmu_whose_metadata_is_not_its_compiled_policy(
    controller_fmu, vessel_fmu, tmp_path, capsys, key, value
):
    fmu = _edited_fmu(controller_fmu, tmp_path / "Controller.fmu", key, value)
    args = ["validate", "--controller-fmu", str(fmu), "--fmu", str(vessel_fmu), "--quiet"]
    code = cli_main([*args, "--scenarios", "paper", "--no-figures"])
    err = capsys.readouterr().err
    assert code == 2, err
    assert err.count("\n") == 1 and f"metadata {key} = " in err and "compiled policy" in err, err


def _run_trained_under(tmp_path: Path, settings: str) -> Path:
    run = tmp_path / "run"
    shutil.copytree(RUNS["relative"], run)
    config = run / "config.toml"
    text = config.read_text()
    assert "\ndisturbance = false\n" in text
    config.write_text(text.replace("\ndisturbance = false\n", f"\n{settings}\n"))
    return run


def test_the_conditions_trained_under_go_into_the_metadata(tmp_path):
    """env.actuation_delay, sensor_latency and disturbance: a number (fixed) or [low, high]."""
    settings = "disturbance = [0.0, 1.5]\nactuation_delay = [0.0, 0.6]\nsensor_latency = 0.25"
    run = _run_trained_under(tmp_path, settings)
    result = export(run, tmp_path / "out", c_code=False, fmu_versions=())
    document = _document(result.onnx_path)
    jsonschema.validate(document, json.loads(SCHEMA.read_text()))
    assert document["cdrloa.actuation_delay"] == [0.0, 0.6]
    assert document["cdrloa.sensor_latency"] == [0.25, 0.25]
    assert document["cdrloa.disturbance_gain"] == [0.0, 1.5]


@pytest.mark.parametrize(
    ("settings", "key"),
    [
        ("disturbance = false\nactuation_delay = [0.6, 0.0]", "env.actuation_delay"),
        ("disturbance = false\nsensor_latency = -1.0", "env.sensor_latency"),
        ("disturbance = 500.0", "env.disturbance"),
    ],
)
def test_export_names_a_bad_training_condition(tmp_path, capsys, settings, key):
    run = _run_trained_under(tmp_path, settings)
    assert cli_main(["export", str(run), "--out", str(tmp_path / "out"), "--no-c"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and key in err and "config.toml" in err, err
