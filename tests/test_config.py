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


def test_a_table_is_checked_as_a_whole_whatever_the_order_of_its_keys():
    """A rule across fields sees the table's keys together: moving the LiDAR's field of view up (fov_down_deg
    above the preset's fov_up_deg) is valid when both are set at once, in either order; the preset is untouched."""
    from schedcp_cli.config import preprocess_preset
    from schedcp_cli.settings import overlay

    preset = preprocess_preset("tiny")
    assert preset.world.lidar.fov_up_deg < 15.0
    for lidar in ({"fov_down_deg": 15.0, "fov_up_deg": 30.0}, {"fov_up_deg": 30.0, "fov_down_deg": 15.0}):
        cfg = overlay(preprocess_preset("tiny"), {"world": {"lidar": lidar}}, "x.toml [preprocess]")
        assert (cfg.world.lidar.fov_down_deg, cfg.world.lidar.fov_up_deg) == (15.0, 30.0)
        assert cfg.world.lidar.beams == preset.world.lidar.beams and cfg.world.test_scenes == preset.world.test_scenes
    assert overlay(preprocess_preset("tiny"), {}, "x.toml [preprocess]") == preset
    with pytest.raises(SchedcpError, match=r"x.toml \[preprocess\].world.lidar: .*low end must be below the high"):
        overlay(preprocess_preset("tiny"), {"world": {"lidar": {"fov_down_deg": 15.0}}}, "x.toml [preprocess]")


def test_options_on_one_config_are_checked_together_whatever_their_order():
    """Options set on one config at once: ASHA's grace period must lie within a trial, and a random search has
    none, so --episodes 500 --scheduler random is valid in either order; alone, --episodes 500 names itself."""
    from schedcp_cli.commands._common import set_options
    from schedcp_cli.scale.tune import TuneConfig

    for opts in ({"episodes": ("--episodes", 500), "scheduler": ("--scheduler", "random")},
                 {"scheduler": ("--scheduler", "random"), "episodes": ("--episodes", 500)}):
        cfg = TuneConfig()
        assert set_options(cfg, opts) is cfg and (cfg.episodes, cfg.scheduler) == (500, "random")
    with pytest.raises(SchedcpError, match=r"^--episodes: grace_episodes = 2000: ASHA's grace period"):
        set_options(TuneConfig(), {"episodes": ("--episodes", 500)})
    with pytest.raises(SchedcpError, match=r"^--episodes = 5: must be >= 100$"):
        set_options(TuneConfig(), {"episodes": ("--episodes", 5), "scheduler": ("--scheduler", "random")})
    cfg = TuneConfig()
    set_options(cfg, {"episodes": ("--episodes", None)})  # an option not given changes nothing
    assert cfg == TuneConfig()
