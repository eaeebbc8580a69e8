"""``dvlbridge eval``: the JSON shape, on a short recording."""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np
import pytest

from dvlbridge.cli import main
from dvlbridge.repair.registry import STAGE_NAMES

PAIRS = {"1,2", "1,3", "1,4", "2,3", "2,4", "3,4"}
METRICS = {"rmse", "mae", "r2", "vaf", "vector_rmse"}


def write_recording(tmp_path: Path, samples: int, interval_s: float) -> Path:
    t = np.arange(samples) * interval_s
    velocity = np.column_stack(
        [2.0 + 0.1 * np.sin(t / 9.0), 0.3 * np.sin(t / 13.0), 0.02 * np.cos(t / 5.0)]
    )
    path = tmp_path / f"DVL_trajectory_{samples}_{interval_s}.csv"
    lines = ["Time [s],DVL X [m/s],DVL Y [m/s],DVL Z [m/s]"]
    lines += [f"{ti},{v[0]},{v[1]},{v[2]}" for ti, v in zip(t, velocity, strict=True)]
    path.write_text("\n".join(lines) + "\n")
    return path


@pytest.fixture
def recording_csv(tmp_path: Path) -> Path:
    return write_recording(tmp_path, 100, 1.0)


def test_json_shape(recording_csv: Path, capsys: pytest.CaptureFixture[str]) -> None:
    code = main(["eval", "--json", "--velocity-csv", str(recording_csv)])
    assert code == 0
    out = json.loads(capsys.readouterr().out)
    names = set(out["estimators"])
    assert names == {*STAGE_NAMES, "chain"}  # every stage and the chain by default
    for report in out["estimators"].values():
        assert set(report) == {"mean", "pairs", "outage", "calibration"}
        assert set(report["calibration"]) == {"paper", "outage"}
        assert set(report["calibration"]["outage"]) == {"1", "5", "10", "30"}
        assert all(
            c > 0
            for c in (report["calibration"]["paper"], *report["calibration"]["outage"].values())
        )
        assert set(report["mean"]) == METRICS
        assert set(report["pairs"]) == PAIRS
        assert all(set(m) == METRICS for m in report["pairs"].values())
        assert set(report["outage"]) == {"1", "5", "10", "30"}
        assert all(set(m) == {"rmse", "vector_rmse"} for m in report["outage"].values())
        mean_rmse = np.mean([m["rmse"] for m in report["pairs"].values()])
        assert report["mean"]["rmse"] == pytest.approx(mean_rmse)
        assert 0.0 < report["mean"]["rmse"] <= report["mean"]["vector_rmse"] + 1e-12
    # on a smooth recording the constrained estimator beats the plain average
    est = out["estimators"]
    assert est["constrained"]["mean"]["vector_rmse"] < est["average"]["mean"]["vector_rmse"]


def test_text_table_and_selected_estimators(
    recording_csv: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    code = main(
        ["eval", "--estimators", "average,constrained", "--velocity-csv", str(recording_csv)]
    )
    assert code == 0
    text = capsys.readouterr().out
    assert "average" in text and "constrained" in text and "missbeamnet" not in text
    rows: dict[str, list[str]] = {}
    for line in text.splitlines():
        cells = line.split()
        if cells and cells[0] in ("average", "constrained"):
            rows.setdefault(cells[0], cells)  # the first table's row
    # the change of RMSE against the average: none for the average, negative when better
    assert rows["average"][6] == "-"
    assert float(rows["constrained"][6].rstrip("%")) < 0


def test_unknown_estimator_and_missing_file(tmp_path: Path) -> None:
    assert main(["eval", "--estimators", "oracle"]) == 2
    assert main(["eval", "--velocity-csv", str(tmp_path / "absent.csv")]) == 1


def test_plot_writes_pngs(recording_csv: Path, tmp_path: Path) -> None:
    pytest.importorskip("matplotlib")
    out = tmp_path / "plots"
    code = main(
        [
            "eval",
            "--estimators",
            "average,constrained",
            "--velocity-csv",
            str(recording_csv),
            "--plot",
            str(out),
        ]
    )
    assert code == 0
    assert sorted(p.name for p in out.iterdir()) == ["errors.png", "speed_0.png"]


@pytest.mark.parametrize(("interval_s", "fits_30s"), [(0.5, True), (0.2, False), (2.0, True)])
def test_any_sampling_interval(
    tmp_path: Path, capsys: pytest.CaptureFixture[str], interval_s: float, fits_30s: bool
) -> None:
    """Outage lengths are seconds: a 30 s outage that does not fit in 100 samples is null."""
    path = write_recording(tmp_path, 100, interval_s)
    code = main(
        [
            "eval",
            "--json",
            "--estimators",
            "constrained,chain",
            "--chain-order",
            "constrained,average",
            "--velocity-csv",
            str(path),
        ]
    )
    assert code == 0
    out = json.loads(capsys.readouterr().out)["estimators"]
    for report in out.values():
        assert (report["outage"]["30"] is not None) is fits_30s
        assert (report["calibration"]["outage"]["30"] is not None) is fits_30s
        assert report["outage"]["1"]["vector_rmse"] > 0
    # the chain of constrained then average answers with constrained while it is trusted
    assert out["chain"]["mean"]["vector_rmse"] <= 1.05 * out["constrained"]["mean"]["vector_rmse"]


def test_time_column_must_increase(tmp_path: Path) -> None:
    path = write_recording(tmp_path, 100, 1.0)
    lines = path.read_text().splitlines()
    lines[5], lines[6] = lines[6], lines[5]
    path.write_text("\n".join(lines) + "\n")
    assert main(["eval", "--estimators", "average", "--velocity-csv", str(path)]) == 1
