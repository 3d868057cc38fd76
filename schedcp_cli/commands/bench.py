"""``schedcp bench env|train|sweep|sb3``: throughput measured side by side in one run (medians and ratios)."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from ..config import resolve_cache_root
from ..errors import SchedcpError
from ._common import CacheOption, console, handle_errors


@handle_errors
def bench_command(
    what: str = typer.Argument(..., help="env (table vs direct environment), train (DDQN throughput), sweep (Ray vs one after another) or sb3 (Stable-Baselines3 on the single vs the batched env)."),
    dataset: str = typer.Option("synthetic-quick", "--dataset"),
    frames: int = typer.Option(8, "--frames", help="env: episodes of the direct mode."),
    steps: int = typer.Option(40, "--steps", help="env: slots per timed run (40 = a whole 200 ms interval)."),
    repeats: Optional[int] = typer.Option(None, "--repeats", help="env / train / sb3: timed repeats, the median is reported (default 5 / 1 / 1)."),
    batch: int = typer.Option(512, "--batch", help="env: episodes the table-driven environment steps at once."),
    episodes: int = typer.Option(3000, "--episodes", help="train / sweep / sb3: episodes to time."),
    envs: int = typer.Option(100, "--envs", help="sb3: episodes the batched VecEnv steps at once."),
    algo: str = typer.Option("dqn", "--algo", help="sb3: dqn (Stable-Baselines3) or qrdqn (sb3-contrib)."),
    reward: str = typer.Option("label-free", "--reward", help="train / sweep / sb3: label-free or label."),
    trials: int = typer.Option(4, "--trials", help="sweep: trainings (seeds 0..trials-1)."),
    threads: str = typer.Option("1,0", "--threads", help="train: torch thread counts timed side by side (0: torch's default)."),
    update: str = typer.Option("fused,autograd", "--update", help="train: DDQN update implementations timed side by side (fused, autograd)."),
    as_json: bool = typer.Option(False, "--json/--no-json", help="Print one JSON object on the last line."),
    cache: Optional[Path] = CacheOption,
) -> None:
    """Benchmarks: `env` (table vs direct mode), `train` (episodes/s by thread count), `sweep` (Ray vs sequential),
    `sb3` (Stable-Baselines3 on the single vs the batched environment)."""
    from ..scale.bench import bench_env, bench_train_variants
    from ..io import write_json

    from ..config import validate_name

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
    elif what == "sb3":
        from ..scale.bench import bench_sb3

        res = bench_sb3(root, dataset, episodes=episodes, envs=envs, algo=algo, reward=reward,
                        repeats=repeats or 1)
        t = Table(title=f"schedcp bench sb3: {algo.upper()} at schedcp train's settings, {episodes} episodes "
                        f"({reward}); median of {res['repeats']} interleaved run(s)")
        t.add_column("trainer")
        t.add_column("episodes/s", justify="right")
        t.add_column("gradient steps", justify="right")
        for key, label in (("single", "SB3 on the single Gymnasium env"),
                           ("batched", f"SB3 on the batched VecEnv ({envs} episodes at once)")):
            t.add_row(label, f"{res[f'{key}_episodes_per_s']:,.1f}", f"{res['runs'][key][0]['gradient_steps']:,}")
        t.add_row("schedcp train (fused DDQN)", f"{res['schedcp_train_episodes_per_s']:,.1f}", "")
        t.add_row("[bold]batched / single[/]", f"[bold]{res['ratio_batched_to_single']:.2f}x[/]", "")
    else:
        raise SchedcpError(f"bench '{what}': expected env, train, sweep or sb3")
    from ..paths import DatasetDir

    d = DatasetDir(root, dataset)
    out = d.result(f"bench_{what}")
    with d.lock(f"bench_{what}", out):
        write_json(out, res)
    console.print(t)
    if as_json:
        print(json.dumps(res))


def register(app: typer.Typer) -> None:
    app.command("bench")(bench_command)
