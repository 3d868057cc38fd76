"""``python -m schedcp_cli.world [--preset quick] [--seed 0]``: generate a world preset in memory, time it and print its
occlusion statistics (:func:`schedcp_cli.world.stats.occlusion_stats`) as JSON. Scenes are streamed, not kept."""

from __future__ import annotations

import argparse
import dataclasses
import json
import time
from collections.abc import Iterator

from ..config import PRESETS, world_preset
from .generate import count_frames, generate_world
from .records import SceneRecord
from .stats import occlusion_stats


def _timed(scenes: Iterator[SceneRecord], clock: dict) -> Iterator[SceneRecord]:
    """Pass scenes through, adding the time spent producing them to ``clock['generation_s']``."""
    while True:
        t0 = time.perf_counter()
        try:
            scene = next(scenes)
        except StopIteration:
            return
        finally:
            clock["generation_s"] += time.perf_counter() - t0
        clock["scenes"] += 1
        yield scene


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(prog="python -m schedcp_cli.world", description=__doc__)
    ap.add_argument("--preset", default="quick", choices=PRESETS)
    ap.add_argument("--seed", type=int, default=None)
    args = ap.parse_args(argv)
    cfg = world_preset(args.preset)
    if args.seed is not None:
        cfg = dataclasses.replace(cfg, seed=args.seed)
    clock = {"generation_s": 0.0, "scenes": 0}
    t0 = time.perf_counter()
    st = occlusion_stats(_timed(generate_world(cfg), clock))
    total = time.perf_counter() - t0
    st.update(preset=args.preset, seed=cfg.seed, scenes=clock["scenes"], planned_frames=count_frames(cfg),
              generation_s=round(clock["generation_s"], 2), stats_s=round(total - clock["generation_s"], 2))
    print(json.dumps(st, indent=2))
    return st


if __name__ == "__main__":
    main()
