"""Unit parsing and config loading."""

from __future__ import annotations

import pytest

from schedcp_cli.config import parse_bandwidths_khz, parse_duration_ms
from schedcp_cli.errors import SchedcpError


@pytest.mark.parametrize("text,expected", [
    ("200-600kHz", [200, 300, 400, 500, 600]),
    ("300kHz", [300]),
    ("0.2-0.6MHz", [200, 300, 400, 500, 600]),
    ("200,300,600kHz", [200, 300, 600]),
    ("250 kHz", [250]),
    ("400000Hz", [400]),
])
def test_bandwidths(text, expected):
    assert parse_bandwidths_khz(text) == pytest.approx(expected)


def test_bandwidth_step():
    assert parse_bandwidths_khz("200-400kHz", step_khz=50) == pytest.approx([200, 250, 300, 350, 400])


@pytest.mark.parametrize("text,needle", [
    ("600-200kHz", "reversed"), ("abcHz", "expected e.g."), ("0kHz", "positive"), ("-100kHz", "positive"),
    ("", "expected e.g."),
])
def test_bad_bandwidths(text, needle):
    with pytest.raises(SchedcpError, match=needle):
        parse_bandwidths_khz(text)


def test_durations():
    assert parse_duration_ms("200ms") == 200 and parse_duration_ms("0.05s") == pytest.approx(50)
    assert parse_duration_ms("20") == 20
    with pytest.raises(SchedcpError):
        parse_duration_ms("fast")
