"""The paper's experiments: files and schema, and the shape of the paper's results."""

from __future__ import annotations

import json

import pytest

from companion import scenario
from sitl import experiments
from sitl.__main__ import main


@pytest.fixture(scope="module")
def comparative(tmp_path_factory):
    out = tmp_path_factory.mktemp("comparative")
    assert main(["experiment", "comparative", "--out", str(out)]) == 0
    return out, json.loads((out / "metrics.json").read_text())


def test_experiment_writes_metrics_report_and_figures(comparative):
    out, doc = comparative
    assert doc["schema"] == experiments.SCHEMA and doc["scenario"] == "comparative"
    assert set(doc["variants"]) == {"with_velocity_estimation", "without_velocity_estimation",
                                    "method_28"}
    for m in doc["variants"].values():
        assert {"rms_m", "rms_axes_m", "sync_index", "circular_variance"} <= set(m)
        assert m["circular_variance"] == pytest.approx(1.0 - m["sync_index"])
    assert doc["parameters"]["core"]["admittance"]["mass_kg"] == 0.1
    for name in ("positions.png", "top_view.png", "trajectories_3d.png", "report.md"):
        assert (out / name).stat().st_size > 1000
    report = (out / "report.md").read_text()
    assert "Table 2" not in report or "0.43" in report
    assert "| with_velocity_estimation | rms_m |" in report


def test_comparative_has_the_papers_shape(comparative):
    """§4.2: RMS with velocity estimation ≤ half of without; [28] at or between; sync with ≥ 0.9
    and above without."""
    v = comparative[1]["variants"]
    w, wo, m28 = (v[k] for k in ("with_velocity_estimation", "without_velocity_estimation",
                                 "method_28"))
    assert w["rms_m"] <= 0.5 * wo["rms_m"]
    assert w["rms_m"] <= m28["rms_m"] <= wo["rms_m"]
    assert w["sync_index"] >= 0.9 and w["sync_index"] > wo["sync_index"]


def test_validation_has_the_papers_shape(tmp_path):
    doc = experiments.run_experiment("validation", tmp_path, figures=False)
    w, wo = doc["variants"]["with_velocity_estimation"], doc["variants"][
        "without_velocity_estimation"]
    assert w["rms_m"] <= 0.5 * wo["rms_m"]
    assert w["sync_index"] >= 0.9 and w["sync_index"] > wo["sync_index"]
    assert w["role_switches"] == 1 and max(w["handover_jump_m"]) < 1e-3


def test_bad_inputs_give_clear_errors(tmp_path, capsys):
    assert main(["experiment", "no-such-scenario"]) == 2
    assert "no scenario named" in capsys.readouterr().err
    bad = tmp_path / "bad.toml"
    bad.write_text("duration_s = 'long'\n")
    assert main(["experiment", str(bad)]) == 2
    assert main(["experiment", "circle", "--param", "admittance.mass_kg=-1"]) == 2
    assert main(["experiment", "circle", "--param", "nonsense.key=1"]) == 2
    err = capsys.readouterr().err
    assert "mass_kg" in err and "nonsense" in err


def test_every_builtin_scenario_loads():
    for name in scenario.BUILTINS:
        sc = scenario.load(name)
        assert sc.name == name and sc.duration_s > 0
