"""The daemon's pure parts: request validation and what it extracts from vision for display."""

from __future__ import annotations

import numpy as np
import pytest

from daemon.errors import ProtocolError
from daemon.io.messages import parse_request
from daemon.loop import vision_record
from daemon.sim import SimulatedStage
from daemon.vision import find_fiducial


@pytest.mark.parametrize(
    ("op", "body", "expect"),
    [
        ("align", b"", (None, None)),
        ("align", b'{"target_px": [400, 240.5]}', ((400.0, 240.5), None)),
        ("target", b'{"target_px": [1.5, 2]}', ((1.5, 2.0), None)),
        ("characterize", b'{"repetitions": 20}', (None, 20)),
        ("stop", b"", (None, None)),
    ],
)
def test_valid_requests(op: str, body: bytes, expect) -> None:
    r = parse_request(op, body, 7)
    assert (r.op, r.id, r.target_px, r.repetitions) == (op, 7, *expect)


@pytest.mark.parametrize(
    ("op", "body", "message"),
    [
        ("fly", b"", "unknown request"),
        ("align", b"[1, 2]", "JSON object"),
        ("align", b"{", "not JSON"),
        ("align", b'{"target_px": [1, 2, 3]}', "target_px"),
        ("align", b'{"target_px": [true, 2]}', "target_px"),
        ("align", b'{"target_px": [Infinity, 2]}', "target_px"),
        ("align", b'{"repetitions": 3}', "unknown field"),
        ("target", b"", "expected a body"),
        ("characterize", b'{"repetitions": 1}', "repetitions"),
        ("characterize", b'{"repetitions": 2.5}', "repetitions"),
    ],
)
def test_invalid_requests_name_the_problem(op: str, body: bytes, message: str) -> None:
    with pytest.raises(ProtocolError, match=message):
        parse_request(op, body, 1)


@pytest.mark.parametrize(
    ("body", "reason", "ignored"),
    [
        (b"", "", ""),
        (b"{}", "", ""),
        (b"null", "", ""),
        (b" \n", "", ""),
        (b'{"reason": "E-stop"}', "E-stop", ""),
        (b'{"reason": "  hand   in the\\nmachine "}', "hand in the machine", ""),
        (b'{"x": 1}', "", 'unknown field "x"'),
        (b'{"reason": "E-stop", "target_px": [1, 2]}', "E-stop", 'unknown field "target_px"'),
        (b'{"reason": 5}', "", "reason = 5 (expected a string)"),
        (b'"stop!"', "", 'a body "stop!" (expected a JSON object)'),
        (b"[1, 2]", "", "a body [1, 2] (expected a JSON object)"),
        (b"not json", "", "not a JSON object"),
        (b"\xff" * 10, "", "not a JSON object"),
        (b"[" * 5000 + b"]" * 5000, "", "not a JSON object"),
        (b'{"reason": "' + b"x" * 5000 + b'"}', "", "not a JSON object"),
    ],
)
def test_a_stop_is_never_refused_whatever_its_body(body: bytes, reason: str, ignored: str) -> None:
    r = parse_request("stop", body, 9)
    assert (r.op, r.id, r.reason) == ("stop", 9, reason)
    assert (ignored in r.ignored) if ignored else r.ignored == ""
    assert len(r.ignored) < 200


@pytest.mark.parametrize(
    ("op", "body", "quoted"),
    [
        ("align", b'{"target_px": [true, false]}', "[true, false]"),
        ("align", b'{"target_px": [NaN, 200]}', "[NaN, 200]"),
        ("align", b'{"target_px": [null, 200]}', "[null, 200]"),
        ("align", b'{"target_px": "abc"}', '"abc"'),
        ("align", b'{"extra": 1}', 'unknown field "extra" for "align"'),
        ("characterize", b'{"repetitions": true}', "repetitions = true"),
        ("characterize", b'{"repetitions": null}', "repetitions = null"),
        ("fly", b"", 'unknown request "fly"'),
    ],
)
def test_errors_quote_what_was_sent_as_json_not_python(op: str, body: bytes, quoted: str) -> None:
    with pytest.raises(ProtocolError) as exc:
        parse_request(op, body, 1)
    assert quoted in str(exc.value)
    for python in ("True", "False", "None", "nan", "'"):
        assert python not in str(exc.value).split(":")[0], str(exc.value)


def test_vision_record_carries_edges_and_the_thresholded_image() -> None:
    stage = SimulatedStage.from_config({"camera": {"dust_count": 2}}, seed=3)
    image, truth = stage.frame()
    v = find_fiducial(image, keep_intermediates=True)
    r = vision_record(5, v, 1.0)
    assert r.found and r.frame_seq == 5
    d = np.hypot(*(r.edge_points_px - np.asarray(truth.center_px)).T)
    assert np.median(np.abs(d[r.edge_inliers] - truth.radius_px)) < 0.1  # points on the edge
    assert r.binary is not None and r.binary_factor >= 1
    bare = vision_record(6, find_fiducial(image), 1.0)
    assert bare.edge_points_px is None and bare.binary is None


@pytest.mark.parametrize(
    ("align", "message"),
    [
        ({"controller": "dp", "adapt_gain": True}, "adapt_gain"),
        ({"controller": "paper", "stop_on": "encoder", "tolerance_um": 0.010}, "half a count"),
        ({"controller": "greedy", "stop_on": "encoder"}, "published rule"),
        ({"margin_um": 0.03}, "margin_um"),
        ({"target_px": [1.0]}, "target_px"),
    ],
)
def test_daemon_config_refuses_combinations_that_cannot_work(align: dict, message: str) -> None:
    from daemon.errors import ConfigError
    from daemon.io.daemon_config import load_daemon_config

    with pytest.raises(ConfigError, match=message):
        cfg, _ = load_daemon_config({"align": align})
        from daemon.control import StepModel
        from daemon.control.factory import make_positioner_factory

        a = cfg.align
        make_positioner_factory(a.controller, [StepModel.paper("x"), StepModel.paper("y")],
                                a.tolerance_um - a.margin_um, stop_on=a.stop_on, adapt_gain=a.adapt_gain)
