"""The live status page: the model, the server, and the page rendered by headless Chromium."""

from __future__ import annotations

import json
import socket
import urllib.request
from pathlib import Path

from support.browser import render
from support.estimates import estimate
from support.status_fixture import NOW, filled_model, serving

from dvlbridge.status.model import StatusModel
from dvlbridge.velocity import NoVelocity


def get(url: str) -> tuple[int, str, bytes]:
    try:
        with urllib.request.urlopen(url, timeout=10) as response:
            return response.status, response.headers["Content-Type"], response.read()
    except urllib.error.HTTPError as err:
        return err.code, err.headers["Content-Type"], err.read()


def test_snapshot_is_strict_json_with_beam_states() -> None:
    snapshot = filled_model().snapshot(NOW)
    text = json.dumps(snapshot, allow_nan=False)
    assert snapshot["beams"] == ["repaired", "valid", "repaired", "valid"]
    assert snapshot["stage"] == "missbeamnet" and snapshot["stage_code"] == 10
    assert len(snapshot["history"]["t"]) == 61 and snapshot["history"]["t"][-1] == 0.0
    assert "NaN" not in text


def test_no_velocity_marks_missing_beams_and_the_reason() -> None:
    model = StatusModel()
    model.no_velocity(NOW, [True, False, True, False], NoVelocity.TOO_FEW_BEAMS, None)
    snapshot = model.snapshot(NOW)
    assert snapshot["beams"] == ["valid", "missing", "valid", "missing"]
    assert snapshot["stage"] is None and snapshot["reason"] == "too_few_beams"
    assert snapshot["range_m"] is None


def test_history_keeps_only_the_last_minutes() -> None:
    model = StatusModel(history_s=60.0)
    for k in range(200):
        model.velocity(NOW + k, [True] * 4, estimate())
    assert len(model.snapshot(NOW + 199)["history"]["t"]) == 61


def test_server_answers_the_page_its_script_and_the_json() -> None:
    with serving(filled_model()) as server:
        base = f"http://127.0.0.1:{server.port}"
        status, kind, body = get(base + "/")
        assert status == 200 and kind.startswith("text/html") and b"/status.js" in body
        status, kind, body = get(base + "/status.js")
        assert status == 200 and kind.startswith("text/javascript")
        status, kind, body = get(base + "/status.json")
        assert status == 200 and json.loads(body)["stats"]["ensembles"] == 1234
        assert get(base + "/missing")[0] == 404


def test_a_silent_client_does_not_block_the_others() -> None:
    with (
        serving(filled_model()) as server,
        socket.create_connection(("127.0.0.1", server.port)) as idle,
    ):
        idle.sendall(b"GET /status.json HTTP/1.1\r\n")  # never finishes its request
        assert get(f"http://127.0.0.1:{server.port}/status.json")[0] == 200


def test_page_renders_live_values_in_chromium(tmp_path: Path) -> None:
    with serving(filled_model()) as server:
        dom = render(f"http://127.0.0.1:{server.port}/", tmp_path / "profile")
    assert '<span class="repaired" id="beam-1">beam 1: repaired</span>' in dom
    assert '<span class="valid" id="beam-2">beam 2: valid</span>' in dom
    assert '<b id="stage">missbeamnet</b>' in dom
    assert '<b id="range">9.50</b>' in dom
    assert "1234" in dom and "velocities_sent" in dom
    assert "EK3_SRC1_POSXY" in dom and 'class="mismatch"' in dom
    assert "origin: confirmed" in dom
    line = dom.split('id="line-north" points="', 1)[1].split('"', 1)[0]
    assert len(line.split()) == 61  # every point of the history drawn
    assert "status unavailable" not in dom
