"""``schedcp train --reward label-free|label``: SchedCP / SchedCP-wl."""

from __future__ import annotations

from pathlib import Path
from typing import Optional

import typer
from rich.table import Table

from ..config import check_number, load_toml, parse_bandwidths_khz, resolve_cache_root, set_field, validate_name
from ..errors import SchedcpError
from ._common import CacheOption, WaitOption, console, console_err, handle_errors


@handle_errors
def train_command(
    reward: str = typer.Option("label-free", "--reward", help="label-free (SchedCP) or label (SchedCP-wl)."),
    episodes: Optional[int] = typer.Option(None, "--episodes", help="Default 30,000 (label-free) / 20,000 (label)."),
    bandwidth: str = typer.Option("300kHz", "--bandwidth", help="Training bandwidth."),
    seed: int = typer.Option(0, "--seed", help="Seed of the first run."),
    seeds: int = typer.Option(1, "--seeds", help="Train this many seeds: seed, seed+1, ..."),
    name: Optional[str] = typer.Option(None, "--name", help="Agent name (default schedcp / schedcp_wl)."),
    resume: bool = typer.Option(False, "--resume/--no-resume", help="Continue from the last checkpoint."),
    time_feature: bool = typer.Option(False, "--time-feature/--no-time-feature", help="Append t/T to the state (not in the paper)."),
    lookahead_feature: bool = typer.Option(False, "--lookahead-feature/--no-lookahead-feature", help="Append each link's next-slot gain, Greedy's lookahead, to the state (not in the paper)."),
    lambda_u: Optional[float] = typer.Option(None, "--lambda-u", help="Weight of the label-free utility (paper: 0.3)."),
    lambda_det: Optional[float] = typer.Option(None, "--lambda-det", help="Weight of Delta L_det in the label reward (paper: 8)."),
    label_term: Optional[str] = typer.Option(None, "--label-term", help="Label reward's detection term: det (the paper's Delta L_det) or objects (signed detection flips of labelled object cells)."),
    lambda_obj: Optional[float] = typer.Option(None, "--lambda-obj", help="Weight of the objects label term (default 4)."),
    lambda_rate: Optional[float] = typer.Option(None, "--lambda-rate", help="Weight of the rate term (paper: 0.04 label-free, 0.02 label)."),
    threads: int = typer.Option(1, "--threads", help="Torch CPU threads (1 is fastest for this small network; 0: torch's default)."),
    config: Optional[Path] = typer.Option(None, "--config", help="TOML with \\[train] / \\[ddqn] tables."),
    dataset: str = typer.Option("synthetic-quick", "--dataset", help="Dataset folder under the cache."),
    wait: bool = WaitOption,
    cache: Optional[Path] = CacheOption,
) -> None:
    """Train the DDQN scheduler on the table-driven environment; validation return every 100 episodes."""
    from ..rl.agents import DEFAULT_EPISODES, REWARDS, TrainStageConfig, run_train
    from ..config import from_dict
    from ..rl.ddqn import DDQNConfig
    from ..scheduling.rewards import LABEL_TERMS
    from ..progress import RichProgress

    if reward not in REWARDS:
        raise SchedcpError(f"--reward '{reward}': expected one of {', '.join(REWARDS)}")
    validate_name(dataset, "--dataset")
    if name is not None:
        validate_name(name, "--name")
    check_number(seeds, "--seeds", minimum=1, integer=True)
    check_number(seed, "--seed", minimum=0, integer=True)
    check_number(threads, "--threads", minimum=0, integer=True)
    if episodes is not None:
        check_number(episodes, "--episodes", minimum=1, integer=True)
    for opt, v in (("--lambda-u", lambda_u), ("--lambda-det", lambda_det), ("--lambda-obj", lambda_obj),
                   ("--lambda-rate", lambda_rate)):
        if v is not None:
            check_number(v, opt, minimum=0.0)
    bws = parse_bandwidths_khz(bandwidth)
    if len(bws) != 1:
        raise SchedcpError(f"--bandwidth {bandwidth}: training takes one bandwidth")
    root = resolve_cache_root(cache)
    doc = load_toml(config, sections=("train", "ddqn")) if config is not None else {}
    rows = []
    for k in range(seeds):
        cfg = TrainStageConfig(dataset=dataset, reward=reward, name=name, bandwidth_khz=bws[0], seed=seed + k,
                               time_feature=time_feature, lookahead_feature=lookahead_feature)
        if "ddqn" in doc:
            cfg.train.ddqn = from_dict(DDQNConfig, doc["ddqn"], where=f"{config} [ddqn]")
        for key, value in doc.get("train", {}).items():
            if key == "ddqn":
                raise SchedcpError(f"{config} [train]: unknown key '{key}'", hint="use a [ddqn] table")
            set_field(cfg.train, key, value, f"{config} [train]")
        cfg.train.torch_threads = threads
        if lambda_u is not None:
            cfg.rewards.lambda_u = lambda_u
        if lambda_det is not None:
            if reward != "label":
                raise SchedcpError("--lambda-det weighs the label reward", hint="use it with --reward label")
            cfg.rewards.lambda_det = lambda_det
        if label_term is not None or lambda_obj is not None:
            if reward != "label":
                raise SchedcpError("--label-term / --lambda-obj shape the label reward", hint="use them with --reward label")
            if label_term is not None and label_term not in LABEL_TERMS:
                raise SchedcpError(f"--label-term '{label_term}': expected {' or '.join(LABEL_TERMS)}")
            if label_term is not None:
                cfg.rewards.label_term = label_term
            if lambda_obj is not None:
                cfg.rewards.lambda_obj = lambda_obj
        if lambda_rate is not None:
            if reward == "label":
                cfg.rewards.lambda_rate_label = lambda_rate
            else:
                cfg.rewards.lambda_rate_free = lambda_rate
        if episodes is not None:
            cfg.train.episodes = episodes
        elif "episodes" not in doc.get("train", {}):
            cfg.train.episodes = DEFAULT_EPISODES[reward]
        with RichProgress(console) as progress:
            res = run_train(cfg, root, resume=resume, progress=progress, wait=wait,
                            on_wait=lambda m: console_err.print(m, highlight=False))
        rows.append(res)
    t = Table(title=f"trained {rows[0].name} ({reward} reward, {bws[0]:g} kHz)")
    for col in ("seed", "episodes", "final val return", "best val return", "episodes/s", "updates/s", "time"):
        t.add_column(col, justify="right")
    for r in rows:
        v = r.curve["val_return"]
        t.add_row(str(r.seed), str(r.curve["episodes"][-1]), f"{v[-1]:.3f}", f"{max(v):.3f}",
                  f"{r.episodes_per_s:.0f}", f"{r.updates_per_s:.0f}", f"{r.elapsed_s:.1f} s")
    console.print(t)
    console.print(f"agents: [bold]{rows[0].agent_dir.parent}[/] (curve: figures/return_curve.png)")


def register(app: typer.Typer) -> None:
    app.command("train")(train_command)
