"""``schedcp bench env|train|sweep|rl|decode|pretrain|preprocess``: throughput measured side by side in one run (medians and ratios)."""

from __future__ import annotations

import json
import os
from pathlib import Path

import typer
from rich.table import Table

from ..config import resolve_cache_root, validate_name
from ..errors import SchedcpError
from ..io import write_json
from ..paths import DatasetDir
from ..perception.config import PRETRAIN_PRESETS
from ._common import CacheOption, console, console_err, figures_table, handle_errors

bench_app = typer.Typer(help="Benchmarks measured side by side in one run (medians and ratios): env, train, sweep, "
                             "rl, decode, pretrain, preprocess; each writes results/bench_<name>.json.",
                        no_args_is_help=True, rich_markup_mode="rich")


# the options every benchmark (or every training benchmark) takes, declared once
MAX_BENCH_TRIALS = 64  # trainings one bench sweep times
MAX_BENCH_BATCH = 100_000  # episodes one bench steps at once: far past any useful batch, checked before allocating
DatasetOption = typer.Option("synthetic-quick", "--dataset", help="Dataset folder under the cache.")
JsonOption = typer.Option(False, "--json/--no-json", help="Print one JSON object on the last line.")
RewardOption = typer.Option("label-free", "--reward", help="label-free or label.")


def _start(dataset: str, cache: Path | None) -> Path:
    validate_name(dataset, "--dataset")
    return resolve_cache_root(cache)


def _finish(root: Path, dataset: str, what: str, res: dict, tables, as_json: bool) -> None:
    """Write ``results/bench_<what>.json`` (under its lock), print the table(s) and, with --json, the JSON."""
    d = DatasetDir(root, dataset)
    out = d.result(f"bench_{what}")
    with d.lock(f"bench_{what}", out):
        write_json(out, res)
    for table in (tables if isinstance(tables, list) else [tables]):
        console.print(table)
    if as_json:
        print(json.dumps(res))


@bench_app.command("env")
@handle_errors
def bench_env_command(
    frames: int = typer.Option(8, "--frames", help="Episodes of the direct mode."),
    steps: int = typer.Option(40, "--steps", help="Slots per timed run (40 = a whole 200 ms interval)."),
    repeats: int = typer.Option(5, "--repeats", help="Timed repeats; the median is reported."),
    batch: int = typer.Option(512, "--batch", help="Episodes the table-driven environment steps at once."),
    subchannels: str = typer.Option("1", "--subchannels", help="Also time the table mode with K subchannels per slot, e.g. 1,4 (side by side with K = 1)."),
    dataset: str = DatasetOption,
    as_json: bool = JsonOption,
    cache: Path | None = CacheOption,
) -> None:
    """The table-driven environment vs the direct mode (the detector run every slot): env-steps/s."""
    from ..scale.bench import bench_env
    from ..scheduling.subchannels import parse_subchannels

    ks = parse_subchannels(subchannels)
    root = _start(dataset, cache)
    if repeats < 1 or frames < 1 or steps < 1 or batch < 1:
        raise SchedcpError("--repeats, --frames, --steps and --batch must be at least 1")
    if batch > MAX_BENCH_BATCH or frames > MAX_BENCH_BATCH:  # checked before anything is allocated for them
        raise SchedcpError(f"--batch {batch} / --frames {frames}: at most {MAX_BENCH_BATCH:,} episodes at once")
    res = bench_env(root, dataset, frames=frames, steps=steps, repeats=repeats, batch=batch, subchannels=tuple(ks))
    t = Table(title="schedcp bench env (median of repeats)")
    t.add_column("mode")
    t.add_column("env-steps/s", justify="right")
    t.add_row(f"table ({res['table_batch']} episodes batched)", f"{res['table_steps_per_s']:,.0f}")
    t.add_row(f"direct ({res['direct_episodes']} episodes)", f"{res['direct_steps_per_s']:,.1f}")
    t.add_row("[bold]ratio[/]", f"[bold]{res['ratio']:,.0f}x[/]")
    t.add_row("max |table - direct|", f"{res['max_abs_difference']:.2e}")
    for k, r in res.get("subchannels", {}).items():
        t.add_row(f"table, K = {k} subchannels ({r['actions']} actions)",
                  f"{r['table_steps_per_s']:,.0f} ({r['slowdown_vs_k1']:.2f}x slower than K = 1)")
    _finish(root, dataset, "env", res, t, as_json)


@bench_app.command("train")
@handle_errors
def bench_train_command(
    episodes: int = typer.Option(3000, "--episodes", help="Episodes to time."),
    reward: str = RewardOption,
    threads: str = typer.Option("1,0", "--threads", help="Torch thread counts timed side by side (0: torch's default)."),
    update: str = typer.Option("autograd,fused", "--update", help="DDQN update implementations timed side by side (fused, autograd)."),
    repeats: int = typer.Option(1, "--repeats", help="Rounds of the variants, interleaved; medians are reported."),
    config: Path | None = typer.Option(None, "--config", help="Time this `schedcp train --config` file's training (seed 0) as `schedcp train` runs it, instead of the paper's settings."),
    validation: str = typer.Option("batched", "--validation", help="With --config: how a run validating at several bandwidths does it, timed side by side (batched, per-bandwidth)."),
    dataset: str = DatasetOption,
    as_json: bool = JsonOption,
    cache: Path | None = CacheOption,
) -> None:
    """DDQN training throughput by update implementation and thread count."""
    from ..scale.bench import VALIDATIONS, bench_train_variants

    root = _start(dataset, cache)
    validations = [v.strip() for v in validation.split(",") if v.strip()]
    if not validations or any(v not in VALIDATIONS for v in validations):
        raise SchedcpError(f"--validation {validation}: expected a comma-separated list of {', '.join(VALIDATIONS)}")
    run = None
    if config is not None:
        from ..rl.train_config import build_train_config
        from .train import _read_config_file

        where = str(config).replace("{", "{{").replace("}", "}}") + " [{section}]"
        run = build_train_config(dataset, _read_config_file(config), where=where)
    elif validation != "batched":
        raise SchedcpError("--validation: only with --config (the paper's settings validate at one bandwidth)")
    try:
        counts = [int(x) for x in threads.split(",") if x.strip()]
    except ValueError:
        raise SchedcpError(f"--threads {threads}: expected comma-separated integers, e.g. 1,0") from None
    cores = os.cpu_count() or 1
    if not counts or any(c < 0 or c > cores for c in counts):
        raise SchedcpError(f"--threads {threads}: expected integers from 0 (torch's default) to {cores} (this "
                           "machine's cores)")
    if episodes < 1:
        raise SchedcpError(f"--episodes {episodes}: must be at least 1")
    updates = [u.strip() for u in update.split(",") if u.strip()]
    if not updates or any(u not in ("fused", "autograd") for u in updates):
        raise SchedcpError(f"--update {update}: expected a comma-separated list of fused, autograd")
    if repeats < 1:
        raise SchedcpError("--repeats must be at least 1")
    res = bench_train_variants(root, dataset, episodes=episodes, reward=reward, threads=counts,
                               updates=updates, repeats=repeats, run=run, validations=validations)
    runs = res["runs"]
    what = f"{config}" if config is not None else f"{reward}, paper settings"
    t = Table(title=f"schedcp bench train ({what}; median of {res['repeats']} run(s) per variant, variants "
                    "interleaved)")
    t.add_column("figure")
    for r in runs:
        th = f"{r['torch_threads']} thread(s)" if r["torch_threads"] else "torch default threads"
        t.add_column(f"{r['update']}, {th}" + (f", {r['validation']} validation" if config is not None else ""),
                     justify="right")
    keys = ["episodes", "elapsed_s", "episodes_per_s", "updates_per_s", "env_steps_per_s", "projected_30000_s",
            "projected_20000_s"]
    if run is not None and f"projected_{run.train.episodes}_s" not in keys:
        keys.append(f"projected_{run.train.episodes}_s")
    for k in keys:
        t.add_row(k, *[f"{r[k]:,.1f}" for r in runs])
    if run is not None:
        t.add_row("best validation return", *[f"{r['best_validation_return']:.4f}" for r in runs])
    t.add_row("[bold]episodes/s ratio[/]", *[f"[bold]{x:.2f}x[/]" for x in res["ratios_to_first"]])
    _finish(root, dataset, "train", res, t, as_json)


@bench_app.command("sweep")
@handle_errors
def bench_sweep_command(
    trials: int = typer.Option(4, "--trials", help="Trainings (seeds 0..trials-1)."),
    episodes: int = typer.Option(3000, "--episodes", help="Episodes per training."),
    reward: str = RewardOption,
    dataset: str = DatasetOption,
    as_json: bool = JsonOption,
    cache: Path | None = CacheOption,
) -> None:
    """Trainings as a Ray sweep vs one after another (identical weights and AP checked)."""
    root = _start(dataset, cache)
    from ..scale.bench import bench_sweep

    if trials < 1 or trials > MAX_BENCH_TRIALS:
        raise SchedcpError(f"--trials {trials}: from 1 to {MAX_BENCH_TRIALS}")
    if episodes < 1:
        raise SchedcpError(f"--episodes {episodes}: must be at least 1")
    res = bench_sweep(root, dataset, trials=trials, episodes=episodes, reward=reward)
    t = Table(title=f"schedcp bench sweep: {trials} trainings of {episodes} episodes")
    t.add_column("figure")
    t.add_column("value", justify="right")
    t.add_row("Ray sweep (s)", f"{res['ray_s']:.1f}")
    t.add_row("one after another (s)", f"{res['sequential_s']:.1f}")
    t.add_row("[bold]speed-up[/]", f"[bold]{res['speedup']:.2f}x[/]")
    t.add_row("identical weights and AP per trial", "yes" if res["identical"] else "[red]NO[/]")
    _finish(root, dataset, "sweep", res, t, as_json)


@bench_app.command("rl")
@handle_errors
def bench_rl_command(
    episodes: int = typer.Option(3000, "--episodes", help="Episodes to time."),
    envs: int = typer.Option(100, "--envs", help="Episodes the batched environment steps at once."),
    libraries: str = typer.Option("sb3,torchrl,tianshou", "--libraries", help="The libraries timed (comma-separated)."),
    algo: str = typer.Option("dqn", "--algo", help="Stable-Baselines3's dqn or sb3-contrib's qrdqn."),
    reward: str = RewardOption,
    repeats: int = typer.Option(1, "--repeats", help="Interleaved rounds; medians are reported."),
    dataset: str = DatasetOption,
    as_json: bool = JsonOption,
    cache: Path | None = CacheOption,
) -> None:
    """Stable-Baselines3, TorchRL and Tianshou on their own single-env path vs the batched environment."""
    from ..scale.bench import RL_LIBRARIES, bench_rl

    root = _start(dataset, cache)
    chosen = _choices("--libraries", libraries, RL_LIBRARIES)
    if episodes < 1 or repeats < 1 or envs < 1 or envs > MAX_BENCH_BATCH:
        raise SchedcpError(f"--episodes, --repeats and --envs must be at least 1 (--envs at most {MAX_BENCH_BATCH:,})")
    total = (2 * len(chosen) + 1) * repeats
    done = []

    def on_run(name: str, run: dict) -> None:  # a line per timed run: the bench takes minutes
        done.append(name)
        console_err.print(f"[{len(done)}/{total}] {name}: {run['episodes_per_s']:,.1f} episodes/s", highlight=False)

    res = bench_rl(root, dataset, tuple(chosen), episodes=episodes, envs=envs, algo=algo, reward=reward,
                   repeats=repeats, on_run=on_run)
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
    _finish(root, dataset, "rl", res, t, as_json)


@bench_app.command("decode")
@handle_errors
def bench_decode_command(
    frames: int = typer.Option(100, "--frames", help="Test frames."),
    repeats: int = typer.Option(3, "--repeats", help="Timed repeats; the median is reported."),
    dataset: str = DatasetOption,
    as_json: bool = JsonOption,
    cache: Path | None = CacheOption,
) -> None:
    """Evaluation's decoding and AP matching: per frame vs batched, on the same received sets."""
    root = _start(dataset, cache)
    from ..scale.bench import bench_decode

    if repeats < 1 or frames < 1:
        raise SchedcpError("--repeats and --frames must be at least 1")
    res = bench_decode(root, dataset, frames=frames, repeats=repeats)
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
    _finish(root, dataset, "decode", res, t, as_json)


@bench_app.command("pretrain")
@handle_errors
def bench_pretrain_command(
    preset: str = typer.Option("quick", "--preset", help="The pretrain preset whose network and batch are timed."),
    threads: str = typer.Option("2,1", "--threads", help="Torch thread counts timed side by side."),
    precision: str = typer.Option("float32,bfloat16", "--precision", help="Backbone precisions timed side by side."),
    data: str = typer.Option("inline,prefetch", "--data", help="Data paths (batch prepared inline, or one step ahead in a worker thread)."),
    tables: str = typer.Option("plain,fast", "--tables", help="Forms of the subset tables (plain masked sum, fast contraction)."),
    load: int = typer.Option(0, "--load", help="Also time every variant beside this many CPU-bound `nice -n 19` "
                             "processes, interleaved with the idle runs (0: idle only)."),
    compiled: str = typer.Option("eager", "--compile", help="Training step forms timed side by side: eager, and "
                                 "backbone (torch.compile of the backbone; its warm-up holds the compile)."),
    train_frames: int = typer.Option(32, "--train-frames", help="Training frames cycled through."),
    steps: int = typer.Option(3, "--steps", help="Optimiser steps per timed run."),
    feature_frames: int = typer.Option(6, "--feature-frames", help="Frames of feature extraction per repeat."),
    repeats: int = typer.Option(5, "--repeats", help="Timed repeats; the median is reported."),
    dataset: str = DatasetOption,
    as_json: bool = JsonOption,
    cache: Path | None = CacheOption,
) -> None:
    """Detector training and feature extraction frames/s by threads, precision and data path, and a profile of a
    training step."""
    root = _start(dataset, cache)
    res, t = _bench_pretrain(root, dataset, preset, threads, precision, data, tables, train_frames,
                             steps, feature_frames, repeats, load, compiled)
    _finish(root, dataset, "pretrain", res, t, as_json)


@bench_app.command("preprocess")
@handle_errors
def bench_preprocess_command(
    preset: str = typer.Option("quick", "--preset", help="The world whose scenes are written in each layout."),
    scenes: int = typer.Option(4, "--scenes", help="Scenes written and read (10 keyframes each in the quick world)."),
    layouts: str = typer.Option("v2xsim,opencood-binary,opencood-ascii", "--layouts",
                                help="Layouts timed side by side; ratios are to the first."),
    repeats: int = typer.Option(3, "--repeats", help="Timed repeats, interleaved; the median is reported."),
    dataset: str = typer.Option("bench-preprocess", "--dataset", help="Cache folder for the layouts and results."),
    as_json: bool = JsonOption,
    cache: Path | None = CacheOption,
) -> None:
    """Reading the same scenes from the V2X-Sim and the OpenCOOD layouts into frames.h5: seconds per million points."""
    from ..config import PRESETS
    from ..scale.bench import PREPROCESS_LAYOUTS, bench_preprocess

    root = _start(dataset, cache)
    if preset not in PRESETS:
        raise SchedcpError(f"--preset {preset}: expected one of {', '.join(PRESETS)}")
    if not 1 <= scenes <= 200 or repeats < 1:
        raise SchedcpError("--scenes must be in 1..200 and --repeats at least 1")
    res = bench_preprocess(root, dataset, preset, scenes, _choices("--layouts", layouts, PREPROCESS_LAYOUTS), repeats)
    t = figures_table(f"schedcp bench preprocess: {res['frames']} keyframes of the {preset} world per layout; median "
                      f"of {repeats}, layouts interleaved",
                      ("layout", "points", "read s", "read s / Mpt", "read ratio", "preprocess s", "preprocess s / Mpt",
                       "preprocess ratio", "same points"))
    for r in res["layouts"]:
        t.add_row(r["layout"], f"{r['points']:,}", f"{r['read_median_s']:.2f}", f"{r['read_s_per_million_points']:.2f}",
                  f"[bold]{r['read_ratio_to_first']:.2f}x[/]", f"{r['preprocess_median_s']:.2f}",
                  f"{r['preprocess_s_per_million_points']:.2f}", f"[bold]{r['preprocess_ratio_to_first']:.2f}x[/]",
                  "yes" if r["same_points_as_first"] else "[red]NO[/]")
    _finish(root, dataset, "preprocess", res, t, as_json)


def _choices(option: str, value: str, allowed: tuple[str, ...]) -> list[str]:
    items = [x.strip() for x in value.split(",") if x.strip()]
    if not items or any(x not in allowed for x in items):
        raise SchedcpError(f"{option} {value}: expected a comma-separated list of {', '.join(allowed)}")
    return list(dict.fromkeys(items))


def _bench_pretrain(root: Path, dataset: str, preset: str, threads: str, precision: str, data: str, tables: str,
                    train_frames: int, steps: int, feature_frames: int, repeats: int, load: int = 0,
                    compiled: str = "eager"):
    from ..perception.throughput import COMPILE_FORMS, MAX_LOAD
    from ..scale.bench import bench_pretrain

    if not 0 <= load <= MAX_LOAD:
        raise SchedcpError(f"--load {load}: expected 0 to {MAX_LOAD} processes")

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
                         train_frames=train_frames, steps=steps, feature_frames=feature_frames, repeats=repeats,
                         loads=(0, load) if load else (0,), compiles=_choices("--compile", compiled, COMPILE_FORMS))
    return res, pretrain_tables(res)


def pretrain_tables(res: dict) -> list[Table]:
    """The tables of ``schedcp bench pretrain``: frames/s per variant, the profiles, loaded / idle and compiled /
    eager where they were timed, and where a frame of feature extraction goes."""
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
    for key, rows in res["load_ratios"].items():
        if rows:
            t = figures_table(f"{key}: beside {rows[0]['load']} CPU-bound nice -n 19 process(es), against idle "
                              "(the same run)", ("variant", "idle frames/s", "loaded frames/s", "loaded / idle"))
            for r in rows:
                t.add_row(r["variant"], f"{r['idle_frames_per_s']:.2f}", f"{r['loaded_frames_per_s']:.2f}",
                          f"[bold]{r['ratio']:.2f}x[/]")
            out.append(t)
    compiled_rows = [r for r in res["train"] if r["compile"] != "eager"]
    if compiled_rows:
        t = figures_table("training step under torch.compile, against the same variant eager (the same run, the "
                          "same weights and batches)", ("variant", "frames/s", "eager frames/s", "compiled / eager",
                                                        "first warm-up s (compile)", "|last loss - first variant's|"))
        for r in compiled_rows:
            twin = next(e for e in res["train"] if e["compile"] == "eager" and all(
                e[k] == r[k] for k in ("threads", "precision", "data", "load")))
            diff = r["loss_difference_to_first"]
            t.add_row(r["variant"], f"{r['frames_per_s']:.2f}", f"{twin['frames_per_s']:.2f}",
                      f"[bold]{r['frames_per_s'] / twin['frames_per_s']:.2f}x[/]", f"{r['warmup_s'][0]:.1f}",
                      "-" if diff is None else f"{diff:.2e}")
        out.append(t)
    fr = [r for r in res["features"] if r["load"] == 0][-1]  # the last idle variant
    t = Table(title=f"where a frame of feature extraction goes: {fr['variant']}")
    t.add_column("stage")
    t.add_column("ms per frame", justify="right")
    for k, v in fr["stages_s_per_frame"].items():
        t.add_row(k, f"{v * 1000:.1f}")
    one = res["one_time_per_frame_s"]
    for k, v in one.items():
        t.add_row(f"(once per training frame) {k}", f"{v * 1000:.1f}")
    out.append(t)
    return out


def register(app: typer.Typer) -> None:
    app.add_typer(bench_app, name="bench")
