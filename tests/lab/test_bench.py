"""``dvlbridge bench``: the JSON shape of a quick run, and the checks that keep it honest.

No timing assertions: only that every figure exists, is positive and comes
from work that was done.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path
from typing import Any

import numpy as np
import pytest

from dvlbridge import config as configuration
from dvlbridge.cli import main
from dvlbridge.config import Config, RepairConfig
from dvlbridge.frames import Ensemble
from dvlbridge.pd0 import decode_all, encode
from dvlbridge.repair.base import HISTORY, PAIRS
from dvlbridge.repair.manifest import read_manifest
from dvlbridge.repair.registry import DEFAULT_ORDER
from dvlbridge.resources import models_dir
from dvlbridge_lab import bench

MODELS = models_dir()
HAVE_MODELS = all((MODELS / f"{n}.onnx").exists() for n in bench.TORCH_NETWORKS)
needs_models = pytest.mark.skipif(not HAVE_MODELS, reason="no trained models in models/")


def _positive(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and value > 0


def _check_percentiles(entry: dict[str, float], keys: tuple[str, ...]) -> None:
    assert set(entry) == set(keys)
    assert all(_positive(entry[k]) for k in keys)
    assert entry["p50"] <= entry["p99"]
    if "max" in keys:
        assert entry["p99"] <= entry["max"]


#: The in-process chain's budget in the quick run. With the default 10 ms, MissBeamNet is
#: given 2 ms (four later stages keep 2 ms each); beside two busy processes, 29 of 200
#: repairs timed out and the bench rightly refused its figure. These tests check what the
#: run did, not how fast: a budget no stage gets near keeps them off the scheduler.
QUICK_BUDGET_MS = "1000"


@pytest.fixture(scope="module")
def quick_result() -> dict[str, Any]:
    budget = ["--budget-ms", QUICK_BUDGET_MS]
    command = ["bench", "--json", "--quick", "--models", str(MODELS), *budget]
    proc = subprocess.run(
        [sys.executable, "-m", "dvlbridge.cli", *command],
        capture_output=True,
        text=True,
        timeout=600,
        check=False,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    result: dict[str, Any] = json.loads(proc.stdout)
    return result


@pytest.mark.hil
@pytest.mark.slow
@needs_models
def test_quick_run_has_the_documented_shape(quick_result: dict[str, Any]) -> None:
    r = quick_result
    assert {
        "chain_latency_us",
        "stage_latency_us",
        "torch_eager_us",
        "decode_ensembles_per_s",
        "e2e_ensembles_per_s",
        "e2e_lost",
        "rss_mb",
        "first_message_s",
        "shadow_core_share_at_10hz",
        "e2e_latency_ms",
        "e2e_latency_loaded_ms",
        "ensemble_wire_ms_115200",
    } <= set(r)
    _check_percentiles(r["e2e_latency_ms"], ("p50", "p99", "max"))
    _check_percentiles(r["e2e_latency_loaded_ms"], ("p50", "p99", "max"))
    assert _positive(r["ensemble_wire_ms_115200"])
    _check_percentiles(r["chain_latency_us"], ("p50", "p99", "max"))
    _check_percentiles(r["details"]["chain"]["shadow_cpu_us"], ("p50", "p99", "max"))
    assert 0.0 < r["shadow_core_share_at_10hz"] < 1.0
    assert {"missbeamnet", "libeamsnet", "average", "constrained"} <= set(r["stage_latency_us"])
    for entry in r["stage_latency_us"].values():
        _check_percentiles(entry, ("p50", "p99"))
    assert r["torch_eager_us"] is not None  # the dev environment has the train extra
    assert set(r["torch_eager_us"]) == set(bench.TORCH_NETWORKS)
    for entry in r["torch_eager_us"].values():
        _check_percentiles(entry, ("p50", "p99"))
    assert set(r["decode_ensembles_per_s"]) == {"vmdas02_os", "sim"}
    assert all(_positive(v) for v in r["decode_ensembles_per_s"].values())
    assert _positive(r["e2e_ensembles_per_s"])
    assert isinstance(r["e2e_lost"], int) and r["e2e_lost"] >= 0
    assert _positive(r["rss_mb"]) and _positive(r["first_message_s"])


@pytest.mark.hil
@pytest.mark.slow
@needs_models
def test_quick_run_did_the_work_it_reports(quick_result: dict[str, Any]) -> None:
    d = quick_result["details"]
    assert d["chain_budget_ms"] == float(QUICK_BUDGET_MS)
    # every timed repair was answered by the first stage the trust rule left, but a few, and
    # often enough by the first stage of the default chain
    assert d["order"] == list(DEFAULT_ORDER)
    chain = d["chain"]
    answered, n = chain["answered_by"], chain["ensembles"]
    assert answered[DEFAULT_ORDER[0]] >= bench.MIN_FIRST_STAGE_SHARE * n
    assert chain["fallbacks"] <= (1.0 - bench.MIN_TRUSTED_SHARE) * n
    assert sum(answered.values()) == n
    assert set(chain["latency_by_stage_us"]) == set(answered)
    assert d["decode"]["vmdas02_os"]["ensembles"] == 690
    assert d["startup"]["stages"].get(DEFAULT_ORDER[0], 0) > 0
    e2e = d["e2e"]
    runs = [e2e["max_speed"], *e2e["sweep"]]
    assert all(run["offered"] > 0 and run["messages"] > 0 for run in e2e["sweep"])
    assert all(run["lost"] == max(0, run["offered"] - run["messages"]) for run in runs)
    lossless = [float(run["speed"]) for run in e2e["sweep"] if run["lost"] == 0]
    if lossless:
        assert max(lossless) == quick_result["e2e_ensembles_per_s"]
        assert quick_result["e2e_lost"] == 0
    assert set(d["targets"]) == set(bench.TARGETS)
    # every latency is of a message matched to its ensemble, some of them repairs
    latency = d["e2e_latency"]
    for run, load in (("quiet", 0), ("loaded", 2), ("loaded_default_scheduling", 2)):
        entry = latency[run]
        assert entry["matched"] == entry["messages"] > 0
        assert entry["written"] == latency["seconds_per_run"] * latency["rate_hz"]
        assert entry["written"] >= entry["messages"]
        assert 0.0 < entry["repaired_share"] < 1.0
        assert entry["load_processes"] == load
        # the daemon's own account of each matched ensemble: every step of it, for each kind
        steps = entry["daemon_us"]
        repaired = round(entry["repaired_share"] * entry["matched"])
        assert steps["repaired"]["ensembles"] == repaired
        assert steps["measured"]["ensembles"] + repaired == entry["matched"]
        assert set(steps["measured"]) == {
            "ensembles",
            "queue_us",
            "pipeline_us",
            "send_us",
            "e2e_us",
            "outside_us",
        }
        assert set(steps["repaired"]) == set(steps["measured"]) | {"repair_us", "finish_us"}
        assert 0.0 < steps["repaired"]["repair_us"]["p50"] <= steps["repaired"]["repair_us"]["max"]
    assert latency["bytes_per_ensemble"] > 0
    for diff in d["stages"]["torch_vs_onnx_max_abs_diff_m_s"].values():
        assert diff <= bench.TORCH_TOLERANCE


def test_percentiles_are_in_microseconds() -> None:
    out = bench.percentiles([i * 1e-6 for i in range(1, 101)])
    assert out["max"] == 100.0
    assert 50.0 <= out["p50"] <= 51.0
    assert 99.0 <= out["p99"] <= 100.0


def test_two_beam_stream_fills_the_history_then_drops_every_pair() -> None:
    frames, complete = bench.two_beam_stream(12)
    assert len(complete) == len(frames) and all(np.all(np.isfinite(b)) for b in complete)
    events = [e for data in frames for e in decode_all(data)[0]]
    assert all(isinstance(e, Ensemble) for e in events)
    missing = [
        tuple(i for i, ok in enumerate(e.bt_valid) if not ok)
        for e in events
        if isinstance(e, Ensemble) and e.bottom_track is not None
    ]
    assert missing[:HISTORY] == [()] * HISTORY
    assert set(missing[HISTORY:]) == set(PAIRS)


def test_decode_rate_refuses_a_stream_that_does_not_decode_as_claimed() -> None:
    ensembles = bench.sim_ensembles(20)
    data = b"".join(encode(e) for e in ensembles)
    assert bench.decode_rate(data, ensembles, 2)["best"] > 0
    with pytest.raises(bench.BenchError):
        bench.decode_rate(data, ensembles[:-1], 1)
    damaged = bytearray(data)
    damaged[len(data) // 2] ^= 0xFF
    with pytest.raises(bench.BenchError):
        bench.decode_rate(bytes(damaged), len(ensembles), 1)


@needs_models
def test_torch_networks_reproduce_the_onnx_ones_and_a_wrong_weight_shows() -> None:
    torch = pytest.importorskip("torch")
    pytest.importorskip("onnx")

    models = MODELS
    manifest = read_manifest(models)
    stages, _ = bench.load_stages(models)
    frames, complete = bench.two_beam_stream(20)
    config = Config(repair=RepairConfig(models_dir=str(models)))
    requests = bench.bench_chain(config, frames, complete, 0).requests
    for name in bench.TORCH_NETWORKS:
        eager = bench.torch_stage(name, models, manifest)
        diff = max(
            float(np.max(np.abs(eager.estimate(r) - stages[name].estimate(r)))) for r in requests
        )
        assert diff <= bench.TORCH_TOLERANCE
        with torch.no_grad():
            for p in eager.net.fc.parameters():
                p.mul_(1.5)
        diff = max(
            float(np.max(np.abs(eager.estimate(r) - stages[name].estimate(r)))) for r in requests
        )
        assert diff > bench.TORCH_TOLERANCE


def test_the_order_is_the_daemons_and_a_wrong_one_is_refused(
    tmp_path: Path, capsys: pytest.CaptureFixture[str]
) -> None:
    """``--order`` reaches the daemon's configuration file as ``[repair] order``; a stage
    that does not exist stops the command before anything is measured."""
    order = ("level_damped", "missbeamnet_damped", "average")
    repair = RepairConfig(order=order, models_dir=str(MODELS))
    config = configuration.load(
        env={}, config_file=bench._daemon_config(repair, tmp_path), require_port=False
    )
    assert config.repair.order == order
    assert config.repair.models_dir == str(MODELS)
    with pytest.raises(SystemExit) as stopped:
        main(["bench", "--order", "level,nonsense"])
    assert stopped.value.code == 2
    assert "unknown repair stage 'nonsense'" in capsys.readouterr().err
