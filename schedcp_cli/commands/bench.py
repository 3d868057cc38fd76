"""``schedcp bench env|train|sweep|rl|decode|pretrain``: throughput measured side by side in one run (medians and ratios)."""

from __future__ import annotations

import json
from pathlib import Path

import typer
from rich.table import Table

from ..config import resolve_cache_root
from ..errors import SchedcpError
from ._common import CacheOption, console, console_err, handle_errors


@handle_errors
def bench_command(
    what: str = typer.Argument(..., help="env (table vs direct environment), train (DDQN throughput), sweep (Ray vs one after another), rl (Stable-Baselines3, TorchRL and Tianshou on their single-env path vs the batched env), decode (evaluation's decoding per frame vs batched) or pretrain (detector training and feature extraction)."),
    dataset: str = typer.Option("synthetic-quick", "--dataset"),
    frames: int = typer.Option(8, "--frames", help="env: episodes of the direct mode; decode: test frames (default 100)."),
    steps: int = typer.Option(40, "--steps", help="env: slots per timed run (40 = a whole 200 ms interval); pretrain: optimiser steps per timed run (default 3)."),
    repeats: int | None = typer.Option(None, "--repeats", help="env / train / rl / pretrain: timed repeats, the median is reported (default 5 / 1 / 1 / 5)."),
    batch: int = typer.Option(512, "--batch", help="env: episodes the table-driven environment steps at once."),
    episodes: int = typer.Option(3000, "--episodes", help="train / sweep / rl: episodes to time."),
    envs: int = typer.Option(100, "--envs", help="rl: episodes the batched environment steps at once."),
    libraries: str = typer.Option("sb3,torchrl,tianshou", "--libraries", help="rl: the libraries timed (comma-separated)."),
    algo: str = typer.Option("dqn", "--algo", help="rl: Stable-Baselines3's dqn or sb3-contrib's qrdqn."),
    reward: str = typer.Option("label-free", "--reward", help="train / sweep / rl: label-free or label."),
    trials: int = typer.Option(4, "--trials", help="sweep: trainings (seeds 0..trials-1)."),
    threads: str | None = typer.Option(None, "--threads", help="train / pretrain: torch thread counts timed side by side (train default 1,0, 0: torch's default; pretrain default 2,1)."),
    precision: str = typer.Option("float32,bfloat16", "--precision", help="pretrain: backbone precisions timed side by side."),
    data: str = typer.Option("inline,prefetch", "--data", help="pretrain: data paths (batch prepared inline, or one step ahead in a worker thread)."),
    tables: str = typer.Option("plain,fast", "--tables", help="pretrain: forms of the subset tables (plain masked sum, fast contraction)."),
    preset: str = typer.Option("quick", "--preset", help="pretrain: the pretrain preset whose network and batch are timed."),
    train_frames: int = typer.Option(32, "--train-frames", help="pretrain: training frames cycled through."),
    feature_frames: int = typer.Option(6, "--feature-frames", help="pretrain: frames of feature extraction per repeat."),
    update: str = typer.Option("fused,autograd", "--update", help="train: DDQN update implementations timed side by side (fused, autograd)."),
    as_json: bool = typer.Option(False, "--json/--no-json", help="Print one JSON object on the last line."),
    cache: Path | None = CacheOption,
) -> None:
    """Benchmarks: `env` (table vs direct mode), `train` (episodes/s by thread count), `sweep` (Ray vs sequential),
    `rl` (Stable-Baselines3, TorchRL and Tianshou on their own single-env path vs the batched environment), `decode`
    (evaluation's decoding and AP matching per frame vs batched), `pretrain` (detector training and feature
    extraction frames/s by threads, precision and data path, and a profile of a training step)."""
    from ..config import validate_name
    from ..io import write_json
    from ..scale.bench import bench_env, bench_train_variants

    validate_name(dataset, "--dataset")
    root = resolve_cache_root(cache)
    if what == "env":
        res = bench_env(root, dataset, frames=frames, steps=steps, repeats=repeats or 5, batch=batch)
        t = Table(title="schedcp bench env (median of repeats)")
        t.add_column("mode")
        t.add_column("env-steps/s", justify="right")
        t.add_row(f"table ({res['table_batch']} episodes batched)", f"{res['table_steps_per_s']:,.0f}")
        t.add_row(f"direct ({res['direct_episodes']} episodes)", f"{res['direct_steps_per_s']:,.1f}")
        t.add_row("[bold]ratio[/]", f"[bold]{res['ratio']:,.0f}x[/]")
        t.add_row("max |table - direct|", f"{res['max_abs_difference']:.2e}")
    elif what == "train":
        threads = threads or "1,0"
        try:
            counts = [int(x) for x in threads.split(",") if x.strip()]
        except ValueError:
            raise SchedcpError(f"--threads {threads}: expected comma-separated integers, e.g. 1,0") from None
        if not counts or any(c < 0 for c in counts):
            raise SchedcpError(f"--threads {threads}: expected integers >= 0")
        updates = [u.strip() for u in update.split(",") if u.strip()]
        if not updates or any(u not in ("fused", "autograd") for u in updates):
            raise SchedcpError(f"--update {update}: expected a comma-separated list of fused, autograd")
        if (repeats or 1) < 1:
            raise SchedcpError("--repeats must be at least 1")
        res = bench_train_variants(root, dataset, episodes=episodes, reward=reward, threads=counts,
                                   updates=updates, repeats=repeats or 1)
        runs = res["runs"]
        t = Table(title=f"schedcp bench train ({reward}, paper settings; median of {res['repeats']} run(s) "
                        "per variant, variants interleaved)")
        t.add_column("figure")
        for r in runs:
            th = f"{r['torch_threads']} thread(s)" if r["torch_threads"] else "torch default threads"
            t.add_column(f"{r['update']}, {th}", justify="right")
        for k in ("episodes", "elapsed_s", "episodes_per_s", "updates_per_s", "env_steps_per_s",
                  "projected_30000_s", "projected_20000_s"):
            t.add_row(k, *[f"{r[k]:,.1f}" for r in runs])
        t.add_row("[bold]episodes/s ratio[/]", *[f"[bold]{x:.2f}x[/]" for x in res["ratios_to_first"]])
    elif what == "sweep":
        from ..scale.bench import bench_sweep

        if trials < 1:
            raise SchedcpError("--trials must be at least 1")
        res = bench_sweep(root, dataset, trials=trials, episodes=episodes, reward=reward)
        t = Table(title=f"schedcp bench sweep: {trials} trainings of {episodes} episodes")
        t.add_column("figure")
        t.add_column("value", justify="right")
        t.add_row("Ray sweep (s)", f"{res['ray_s']:.1f}")
        t.add_row("one after another (s)", f"{res['sequential_s']:.1f}")
        t.add_row("[bold]speed-up[/]", f"[bold]{res['speedup']:.2f}x[/]")
        t.add_row("identical weights and AP per trial", "yes" if res["identical"] else "[red]NO[/]")
    elif what == "rl":
        from ..scale.bench import RL_LIBRARIES, bench_rl

        chosen = _choices("--libraries", libraries, RL_LIBRARIES)
        total = (2 * len(chosen) + 1) * (repeats or 1)
        done = []

        def on_run(name: str, run: dict) -> None:  # a line per timed run: the bench takes minutes
            done.append(name)
            console_err.print(f"[{len(done)}/{total}] {name}: {run['episodes_per_s']:,.1f} episodes/s", highlight=False)

        res = bench_rl(root, dataset, tuple(chosen), episodes=episodes, envs=envs, algo=algo, reward=reward,
                       repeats=repeats or 1, on_run=on_run)
        t = Table(title=f"schedcp bench rl: DQN at schedcp train's settings, {episodes} episodes ({reward}); "
                        f"median of {res['repeats']} interleaved run(s)")
        t.add_column("trainer")
        t.add_column("single env (episodes/s)", justify="right")
        t.add_column(f"batched, {envs} at once (episodes/s)", justify="right")
        t.add_column("batched / single", justify="right")
        names = {"sb3": f"Stable-Baselines3 {algo.upper()}", "torchrl": "TorchRL DQN", "tianshou": "Tianshou DQN"}
        for lib, r in res["libraries"].items():
            t.add_row(names[lib], f"{r['single_episodes_per_s']:,.1f}", f"{r['batched_episodes_per_s']:,.1f}",
                      f"[bold]{r['ratio_batched_to_single']:.1f}x[/]")
        t.add_row("schedcp train (fused DDQN)", "", f"{res['schedcp_train_episodes_per_s']:,.1f}", "")
    elif what == "decode":
        from ..scale.bench import bench_decode

        if (repeats or 3) < 1 or frames < 1:
            raise SchedcpError("--repeats and --frames must be at least 1")
        res = bench_decode(root, dataset, frames=frames if frames != 8 else 100, repeats=repeats or 3)
        t = Table(title=f"schedcp bench decode: {res['lookups']} received sets ({', '.join(res['policies'])} at "
                        f"{', '.join(f'{b:g}' for b in res['bandwidths_khz'])} kHz on {res['frames']} test frames), "
                        f"{res['decodes']} distinct decodes; median of {res['repeats']}")
        t.add_column("path")
        t.add_column("s", justify="right")
        t.add_column("ms per decode", justify="right")
        t.add_row("per frame (FrameMatcher.matches)", f"{res['per_frame_s']:.2f}", f"{res['per_frame_ms_per_decode']:.2f}")
        t.add_row("batched (BatchFrameMatcher.matches_many)", f"{res['batched_s']:.2f}",
                  f"{res['batched_ms_per_decode']:.2f}")
        t.add_row("[bold]ratio[/]", f"[bold]{res['ratio']:.1f}x[/]", "")
        t.add_row("identical matches", "yes" if res["identical"] else "[red]NO[/]", "")
    elif what == "pretrain":
        res, t = _bench_pretrain(root, dataset, preset, threads or "2,1", precision, data, tables, train_frames,
                                 steps if steps != 40 else 3, feature_frames, repeats or 5)
    else:
        raise SchedcpError(f"bench '{what}': expected env, train, sweep, rl, decode or pretrain")
    from ..paths import DatasetDir

    d = DatasetDir(root, dataset)
    out = d.result(f"bench_{what}")
    with d.lock(f"bench_{what}", out):
        write_json(out, res)
    for table in (t if isinstance(t, list) else [t]):
        console.print(table)
    if as_json:
        print(json.dumps(res))


def _choices(option: str, value: str, allowed: tuple[str, ...]) -> list[str]:
    items = [x.strip() for x in value.split(",") if x.strip()]
    if not items or any(x not in allowed for x in items):
        raise SchedcpError(f"{option} {value}: expected a comma-separated list of {', '.join(allowed)}")
    return list(dict.fromkeys(items))


def _bench_pretrain(root: Path, dataset: str, preset: str, threads: str, precision: str, data: str, tables: str,
                    train_frames: int, steps: int, feature_frames: int, repeats: int):
    from ..perception.config import PRETRAIN_PRESETS
    from ..scale.bench import bench_pretrain

    try:
        counts = list(dict.fromkeys(int(x) for x in threads.split(",") if x.strip()))
    except ValueError:
        raise SchedcpError(f"--threads {threads}: expected comma-separated positive integers, e.g. 2,1") from None
    if not counts or any(c < 1 for c in counts):
        raise SchedcpError(f"--threads {threads}: expected positive integers")
    if preset not in PRETRAIN_PRESETS:
        raise SchedcpError(f"--preset {preset}: expected one of {', '.join(PRETRAIN_PRESETS)}")
    for name, v in (("--repeats", repeats), ("--steps", steps), ("--train-frames", train_frames),
                    ("--feature-frames", feature_frames)):
        if v < 1:
            raise SchedcpError(f"{name} must be at least 1")
    res = bench_pretrain(root, dataset, preset, threads=counts,
                         precisions=_choices("--precision", precision, ("float32", "bfloat16")),
                         data=_choices("--data", data, ("inline", "prefetch")),
                         tables=_choices("--tables", tables, ("plain", "fast")),
                         train_frames=train_frames, steps=steps, feature_frames=feature_frames, repeats=repeats)
    st = res["settings"]
    out = []
    for key, title in (("train", f"training step ({st['steps']} steps of {st['batch_size']} frames per repeat)"),
                       ("features", f"feature extraction incl. subset tables and HDF5 write ({st['feature_frames']} "
                                    "frames per repeat)")):
        t = Table(title=f"schedcp bench pretrain: {title}; median of {st['repeats']}, variants interleaved")
        t.add_column("variant")
        t.add_column("frames/s", justify="right")
        t.add_column("runs", justify="right")
        t.add_column("ratio to the first (before)", justify="right")
        t.add_column("best run, its ratio", justify="right")
        for r in res[key]:
            t.add_row(r["variant"], f"{r['frames_per_s']:.2f}", " ".join(f"{x:.2f}" for x in r["runs"]),
                      f"[bold]{r['ratio']:.2f}x[/]", f"{r['best']:.2f}, {r['best_ratio']:.2f}x")
        out.append(t)
    for p in res["profile"]:
        t = Table(title=f"where a training step's time goes: {p['variant']} ({p['total_s'] * 1000:.0f} ms per step)")
        t.add_column("stage")
        t.add_column("ms", justify="right")
        t.add_column("share", justify="right")
        for k, v in p["stages_s"].items():
            t.add_row(k, f"{v * 1000:.1f}", f"{p['share'][k]:.0%}")
        out.append(t)
    fr = res["features"][-1]
    t = Table(title=f"where a frame of feature extraction goes: {fr['variant']}")
    t.add_column("stage")
    t.add_column("ms per frame", justify="right")
    for k, v in fr["stages_s_per_frame"].items():
        t.add_row(k, f"{v * 1000:.1f}")
    one = res["one_time_per_frame_s"]
    for k, v in one.items():
        t.add_row(f"(once per training frame) {k}", f"{v * 1000:.1f}")
    out.append(t)
    return res, out


def register(app: typer.Typer) -> None:
    app.command("bench")(bench_command)
