"""``schedcp train --reward label-free|label``: SchedCP / SchedCP-wl."""

from __future__ import annotations

import copy
from pathlib import Path

import typer
from rich.table import Table

from ..config import MAX_SEED, check_number, load_toml, parse_bandwidths_khz, resolve_cache_root
from ..errors import SchedcpError
from ..progress import RichProgress
from ..scheduling.rewards import REWARD_KINDS
from ..settings import assign
from ._common import CacheOption, WaitOption, console, console_err, handle_errors, set_options, shown


@handle_errors
def train_command(
    reward: str | None = typer.Option(None, "--reward", help="label-free (SchedCP, the default) or label (SchedCP-wl)."),
    episodes: int | None = typer.Option(None, "--episodes", help="Default 30,000 (label-free) / 20,000 (label)."),
    bandwidth: str | None = typer.Option(None, "--bandwidth", help="Training bandwidth (default 300kHz)."),
    bandwidth_mix: str | None = typer.Option(None, "--bandwidth-mix", help="Train over a mixture: each episode's bandwidth drawn log-uniformly over LOW,HIGH (e.g. 25,600kHz; not in the paper)."),
    subchannels: int | None = typer.Option(None, "--subchannels", help="K subchannels of W/K per slot, each to one collaborator (default 1, the paper's one link per slot; docs/scheduling.md)."),
    seed: int = typer.Option(0, "--seed", help="Seed of the first run."),
    seeds: int = typer.Option(1, "--seeds", help="Train this many seeds: seed, seed+1, ..."),
    name: str | None = typer.Option(None, "--name", help="Agent name (default schedcp / schedcp_wl)."),
    resume: bool = typer.Option(False, "--resume/--no-resume", help="Continue from the last checkpoint."),
    time_feature: bool | None = typer.Option(None, "--time-feature/--no-time-feature", help="Append t/T to the state (not in the paper)."),
    lookahead_feature: bool | None = typer.Option(None, "--lookahead-feature/--no-lookahead-feature", help="Append each link's next-slot gain, Greedy's lookahead, to the state (not in the paper)."),
    progress_feature: bool | None = typer.Option(None, "--progress-feature/--no-progress-feature", help="Append the share of its cells each collaborator has sent (not in the paper)."),
    bandwidth_feature: bool | None = typer.Option(None, "--bandwidth-feature/--no-bandwidth-feature", help="Append log2(W / 300 kHz) to the state (not in the paper)."),
    lambda_u: float | None = typer.Option(None, "--lambda-u", help="Weight of the label-free utility (paper: 0.3)."),
    lambda_det: float | None = typer.Option(None, "--lambda-det", help="Weight of Delta L_det in the label reward (paper: 8)."),
    label_term: str | None = typer.Option(None, "--label-term", help="Label reward's detection term: det (the paper's Delta L_det) or objects (signed detection flips of labelled object cells)."),
    lambda_obj: float | None = typer.Option(None, "--lambda-obj", help="Weight of the objects label term (default 4)."),
    lambda_rate: float | None = typer.Option(None, "--lambda-rate", help="Weight of the rate term (paper: 0.04 label-free, 0.02 label)."),
    workers: int = typer.Option(0, "--workers", help="With --seeds: trainings run at once in worker processes (0: one per CPU core, at most one per seed); the agents are the same either way."),
    threads: int | None = typer.Option(None, "--threads", help="Torch CPU threads (default 1, the fastest for this small network; 0: torch's default)."),
    config: Path | None = typer.Option(None, "--config", help="TOML with \\[train] (the run and the schedule), \\[ddqn] and \\[reward] tables; options given override it."),
    dataset: str | None = typer.Option(None, "--dataset", help="Dataset folder under the cache (default synthetic-quick)."),
    tensorboard: Path | None = typer.Option(None, "--tensorboard", help="Also write the validation return, losses, epsilon and episodes/s as TensorBoard events under DIR/<name>/seed_<k> (pip install -e \".[tensorboard]\"); the agent is the same either way."),
    wait: bool = WaitOption,
    cache: Path | None = CacheOption,
) -> None:
    """Train the DDQN scheduler on the table-driven environment; validation return every 100 episodes."""
    from ..rl.agents import train_workers
    from ..rl.train_config import build_train_config
    from ..scheduling.env import EnvConfig

    check_number(seeds, "--seeds", minimum=1, maximum=1000, integer=True)
    check_number(seed, "--seed", minimum=0, maximum=MAX_SEED - seeds + 1, integer=True)
    check_number(workers, "--workers", minimum=0, maximum=256, integer=True)
    if tensorboard is not None:
        from ..rl.tensorboard import require_tensorboard

        require_tensorboard()
    sections = _read_config_file(config)
    if reward is not None:
        assign(EnvConfig(), "reward", reward, "--reward")  # the option's own error, before the file's defaults
        sections["train"]["reward"] = reward
    where = str(config or "schedcp train").replace("{", "{{").replace("}", "}}") + " [{section}]"
    # the file's run, every key and value checked as it is built; then each option given, checked as it is set
    base = build_train_config("synthetic-quick", sections, where=where)  # --dataset, if given, below
    reward = base.env.reward
    mix = None if bandwidth_mix is None else tuple(parse_bandwidths_khz(
        bandwidth_mix, option="--bandwidth-mix", count=2, expected="expected LOW,HIGH, e.g. 25,600kHz"))
    set_options(base, {
        "dataset": ("--dataset", dataset), "name": ("--name", name),
        "env.bandwidth_khz": ("--bandwidth", None if bandwidth is None else parse_bandwidths_khz(
            bandwidth, count=1, expected="training takes one bandwidth")[0]),
        "env.bandwidth_mix_khz": ("--bandwidth-mix", mix),
        "env.time_feature": ("--time-feature", time_feature),
        "env.lookahead_feature": ("--lookahead-feature", lookahead_feature),
        "env.progress_feature": ("--progress-feature", progress_feature),
        "env.bandwidth_feature": ("--bandwidth-feature", bandwidth_feature),
        "env.subchannels": ("--subchannels", subchannels),
        **{f"env.rewards.{key}": value for key, value in
           _reward_options(reward, lambda_u, lambda_det, label_term, lambda_obj, lambda_rate).items()},
        "train.torch_threads": ("--threads", threads), "train.episodes": ("--episodes", episodes)})
    root = resolve_cache_root(cache)
    cfgs, resumes = _seed_runs(base, seed, seeds, resume, root)
    rows = _train_seeds(cfgs, resumes, root, train_workers(seeds, workers), wait, tensorboard)
    _print_trained(rows, cfgs[0], reward)


def _seed_runs(base, seed: int, seeds: int, resume: bool, root: Path) -> tuple[list, list[bool]]:
    """The run of each seed (``base`` with seed, seed + 1, ...) and whether it resumes. One rule for one seed and
    for many: ``--resume`` continues every seed that has a checkpoint (refused by the training itself where that
    checkpoint is of another config, so nothing is overwritten) and starts a seed with nothing under its folder from
    the start, saying so; where no seed has anything to resume, the first resumes and its one-line error says why."""
    from ..rl.agents import AGENT_CHECKPOINT, agent_dir

    cfgs = []
    for k in range(seeds):
        cfg = copy.deepcopy(base)
        cfg.env.seed = seed + k
        cfgs.append(cfg)
    if not resume:
        return cfgs, [False] * seeds
    there = [(agent_dir(root, c.dataset, c.agent_name, c.seed) / AGENT_CHECKPOINT).is_file() for c in cfgs]
    if not any(there):
        return cfgs, [True] + [False] * (seeds - 1)  # the first run's refusal names what is missing
    for k, found in enumerate(there):
        if not found:
            console.print(f"seed {seed + k}: nothing to resume, trained from the start", highlight=False)
    return cfgs, there


def _train_seeds(cfgs: list, resumes: list[bool], root: Path, n_workers: int, wait: bool,
                 tensorboard: Path | None = None) -> list:
    """The seeds one after another (a progress bar each) or ``n_workers`` at a time in worker processes."""
    from ..rl.agents import run_train, run_train_seeds

    rows = []
    if n_workers == 1:
        for cfg, resume_seed in zip(cfgs, resumes, strict=True):
            with RichProgress(console) as progress:
                rows.append(run_train(cfg, root, resume=resume_seed, progress=progress, wait=wait,
                                      on_wait=lambda m: console_err.print(m, highlight=False, markup=False),
                                      tensorboard=tensorboard))
    else:
        with RichProgress(console) as progress:
            task = progress.add(f"training {len(cfgs)} seeds of {cfgs[0].agent_name}, {n_workers} at a time", len(cfgs))
            rows = run_train_seeds(cfgs, root, resumes, n_workers, wait=wait,
                                   on_done=lambda r: progress.advance(task, 1, seed=r.seed), tensorboard=tensorboard)
    return rows


def _read_config_file(config: Path | None) -> dict[str, dict]:
    """--config's [train] (the run: reward, bandwidth, state options, bandwidth mixture; the DDQN schedule:
    TrainConfig fields), [ddqn] and [reward] tables as sections of :func:`~schedcp_cli.rl.train_config.
    build_train_config`, which checks every key and value. The seed comes from --seed / --seeds only."""
    doc = load_toml(config, sections=("train", "ddqn", "reward")) if config is not None else {}
    if "seed" in doc.get("train", {}):
        raise SchedcpError(f"{config} [train]: unknown key 'seed'", hint="use --seed / --seeds")
    return {"train": dict(doc.get("train", {})), "ddqn": dict(doc.get("ddqn", {})), "reward": dict(doc.get("reward", {}))}


def _reward_options(reward: str, lambda_u, lambda_det, label_term, lambda_obj, lambda_rate
                    ) -> dict[str, tuple[str, float | str]]:
    """The reward weights the options set, as ``{field: (option, value)}`` (one that shapes only other kinds' rewards
    is refused); which kind reads which weight is the kind's own (:data:`~schedcp_cli.scheduling.rewards.
    REWARD_KINDS`)."""
    def readers(field: str) -> str:
        return " / ".join(k.name for k in REWARD_KINDS.values() if field in k.weights)

    kind = REWARD_KINDS[reward]
    weights: dict[str, tuple[str, float | str]] = {}
    if lambda_u is not None:
        weights["lambda_u"] = ("--lambda-u", lambda_u)
    if lambda_det is not None:
        if "lambda_det" not in kind.weights:
            raise SchedcpError(f"--lambda-det weighs the {readers('lambda_det')} reward",
                               hint=f"use it with --reward {readers('lambda_det')}")
        weights["lambda_det"] = ("--lambda-det", lambda_det)
    if label_term is not None or lambda_obj is not None:
        if "label_term" not in kind.weights:
            raise SchedcpError(f"--label-term / --lambda-obj shape the {readers('label_term')} reward",
                               hint=f"use them with --reward {readers('label_term')}")
        if label_term is not None:
            weights["label_term"] = ("--label-term", label_term)
        if lambda_obj is not None:
            weights["lambda_obj"] = ("--lambda-obj", lambda_obj)
    if lambda_rate is not None:
        weights[kind.rate_weight] = ("--lambda-rate", lambda_rate)
    return weights


def _print_trained(rows: list, cfg, reward: str) -> None:
    """The table of trained seeds (episodes, validation returns, throughput) and where the agents landed."""
    env0 = cfg.env
    trained_at = (f"{env0.bandwidth_mix_khz[0]:g}-{env0.bandwidth_mix_khz[1]:g} kHz mixture"
                  if env0.bandwidth_mix_khz else f"{env0.bandwidth_khz:g} kHz")
    t = Table(title=f"trained {rows[0].name} ({reward} reward, {trained_at})")
    for col in ("seed", "episodes", "final val return", "best val return", "kept val return", "episodes/s",
                "updates/s", "time"):
        t.add_column(col, justify="right")
    for r in rows:
        v = r.curve["val_return"]
        kept = (r.curve.get("kept") or {}).get("val_return")
        t.add_row(str(r.seed), str(r.curve["episodes"][-1]), f"{v[-1]:.3f}", f"{max(v):.3f}",
                  "-" if kept is None else f"{kept:.3f}", f"{r.episodes_per_s:.0f}", f"{r.updates_per_s:.0f}",
                  f"{r.elapsed_s:.1f} s")
    console.print(t)
    weights = (rows[0].curve.get("kept") or {}).get("weights")
    if weights:
        console.print(f"kept weights (what eval schedules with): {weights}")
    console.print(f"agents: [bold]{shown(rows[0].agent_dir.parent)}[/] (curve: figures/return_curve.png)")


def register(app: typer.Typer) -> None:
    app.command("train")(train_command)
