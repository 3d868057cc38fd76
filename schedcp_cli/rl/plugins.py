"""One ``schedcp eval`` plug-in for any Q-network: a Linear/ReLU stack saved as data, whatever library trained it.

``save_q_network(path, layers, ...)`` writes a ``.pt`` file holding tensors and plain values only (loaded back with
``torch.load(weights_only=True)``: a model file never runs code): the (weight, bias) of each Linear layer, ReLU
between them, and the observation layout it was trained on (collaborators N, ``time_feature``,
``lookahead_feature``; eq. (state) in :func:`~schedcp_cli.scheduling.env.state_dim`), plus the number of quantiles
for a distributional head (the Q-value is their mean). ``q_network_layers(module)`` reads the layers off a
``torch.nn`` module made of Linear and ReLU layers (an SB3 ``q_net``, a TorchRL or Tianshou MLP, a hand-written
``nn.Sequential``).

``QNetworkScheduler`` (``--methods 'mine=schedcp_cli.rl.plugins:QNetworkScheduler' --method-option
'mine.model=path/q_{seed}.pt'``) acts as schedcp's own agents do: the argmax of the Q-values over the collaborators
present. It checks the file's layout against the environment at ``reset`` (one-line error otherwise) and refuses
weights that are not finite. ``trained_per_seed = True``: its comparisons add the between-seed variance.
"""

from __future__ import annotations

import io
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from ..errors import SchedcpError
from ..io import atomic_path, read_checked_zip
from ..paths import DatasetDir
from ..scheduling.env import state_dim
from ..scheduling.policies import masked_argmax
from ..scheduling.rewards import REWARD_KINDS

FORMAT = "schedcp-q-network/1"


def q_network_layers(module: Any) -> list[tuple[Any, Any]]:
    """The (weight, bias) of each Linear layer of a module made of Linear and ReLU layers only, in order."""
    import torch

    layers = []
    for child in module.modules():
        if child is module and not isinstance(child, torch.nn.Linear):
            continue
        if isinstance(child, torch.nn.Linear):
            bias = child.bias if child.bias is not None else torch.zeros(child.out_features)
            layers.append((child.weight.detach().cpu().clone(), bias.detach().cpu().clone()))
        elif isinstance(child, (torch.nn.ReLU, torch.nn.Sequential, torch.nn.ModuleList, torch.nn.Identity,
                                torch.nn.Flatten)):
            continue
        elif len(list(child.children())) == 0:
            raise SchedcpError(f"q_network_layers: {type(child).__name__} is not a Linear or ReLU layer",
                               hint="the plug-in reads Linear/ReLU stacks only")
    if not layers:
        raise SchedcpError("q_network_layers: the module has no Linear layer")
    return layers


def save_q_network(path: str | Path, layers: Sequence[tuple[Any, Any]], *, collaborators: int,
                   time_feature: bool = False, lookahead_feature: bool = False, quantiles: int = 1,
                   source: str = "") -> Path:
    """Write a Q-network for :class:`QNetworkScheduler` (atomically): ``layers`` as (weight (out, in), bias (out,))
    with ReLU between, trained on observations of ``collaborators`` links and the given features."""
    import torch

    tensors = {}
    for i, (w, b) in enumerate(layers):
        tensors[f"{i}.weight"] = torch.as_tensor(w, dtype=torch.float32).detach().cpu().contiguous()
        tensors[f"{i}.bias"] = torch.as_tensor(b, dtype=torch.float32).detach().cpu().contiguous()
    obs_dim = state_dim(int(collaborators), bool(time_feature), bool(lookahead_feature))
    if int(tensors["0.weight"].shape[1]) != obs_dim:
        raise SchedcpError(f"save_q_network: the first layer takes {tensors['0.weight'].shape[1]} inputs, the "
                           f"observation of {collaborators} collaborators has {obs_dim}")
    payload = {"format": FORMAT, "layers": tensors, "num_layers": len(layers), "collaborators": int(collaborators),
               "time_feature": bool(time_feature), "lookahead_feature": bool(lookahead_feature),
               "quantiles": int(quantiles), "source": str(source)}
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    buf = io.BytesIO()
    torch.save(payload, buf)
    with atomic_path(path) as tmp:
        tmp.write_bytes(buf.getvalue())
    return path


def load_q_network(path: str | Path) -> dict[str, Any]:
    """A file of :func:`save_q_network`, read as data and checked (format, shapes, finite weights)."""
    import torch

    path = Path(path)
    if not path.is_file():
        raise SchedcpError(f"{path}: no such Q-network file", hint="save one with schedcp_cli.rl.plugins."
                                                                     "save_q_network")
    data = read_checked_zip(path, "Q-network file", "save it again with schedcp_cli.rl.plugins.save_q_network")
    try:
        payload = torch.load(io.BytesIO(data), map_location="cpu", weights_only=True)
    except Exception as exc:  # a corrupt or foreign file: one line
        raise SchedcpError(f"{path}: not a readable Q-network file ({type(exc).__name__}: {exc})") from None
    if not isinstance(payload, dict) or payload.get("format") != FORMAT:
        raise SchedcpError(f"{path}: not a {FORMAT} file", hint="save it with schedcp_cli.rl.plugins.save_q_network")
    try:
        n = int(payload["num_layers"])
        layers = [(payload["layers"][f"{i}.weight"], payload["layers"][f"{i}.bias"]) for i in range(n)]
    except (KeyError, TypeError, ValueError) as exc:
        raise SchedcpError(f"{path}: missing layer {exc}") from None
    for i, (w, b) in enumerate(layers):
        if w.ndim != 2 or b.shape != (w.shape[0],) or (i and w.shape[1] != layers[i - 1][0].shape[0]):
            raise SchedcpError(f"{path}: layer {i} has shapes {tuple(w.shape)} / {tuple(b.shape)} that do not chain")
        if not (torch.isfinite(w).all() and torch.isfinite(b).all()):
            raise SchedcpError(f"{path}: layer {i} holds weights that are not finite (NaN or inf)")
    return {**{k: payload[k] for k in ("collaborators", "time_feature", "lookahead_feature", "quantiles",
                                        "source")}, "layers": layers}


class LinearQScheduler:
    """Acting from a Linear/ReLU Q-network: the argmax of the Q-values (the mean over quantiles) over the present
    collaborators. Subclasses fill ``layers``, ``obs_dim``, ``num_actions``, ``n_quantiles`` and the features."""

    name = "qnet"
    trained_per_seed = True  # one network per training seed: comparisons add the between-seed variance
    layers: list[tuple[Any, Any]]
    obs_dim: int
    num_actions: int
    n_quantiles: int = 1
    time_feature: bool = False
    lookahead_feature: bool = False
    model_path: str = ""

    def reset(self, env: Any) -> None:
        want = state_dim(env.n, self.time_feature, self.lookahead_feature)
        if (self.obs_dim, self.num_actions) != (want, env.num_actions):
            raise SchedcpError(
                f"{self.model_path}: the model maps {self.obs_dim} observations to {self.num_actions} actions, the "
                f"environment has {want} observations and {env.num_actions} actions",
                hint="set time_feature / lookahead_feature as in training (--method-option NAME.time_feature=true)")
        self.env = env

    def q_values(self, obs: np.ndarray) -> np.ndarray:
        """(E, N) Q-values (a distributional head: the mean of its quantiles)."""
        import torch

        x = torch.as_tensor(np.asarray(obs, np.float32))
        with torch.no_grad():
            for k, (w, b) in enumerate(self.layers):
                x = torch.nn.functional.linear(x, w, b)
                if k < len(self.layers) - 1:
                    x = torch.relu(x)
        q = x.numpy()
        if self.n_quantiles > 1:
            q = q.reshape(len(q), self.n_quantiles, self.num_actions).mean(1)
        return q

    def act(self, obs: np.ndarray, info: dict[str, Any]) -> np.ndarray:
        cfg = self.env.cfg
        if (cfg.time_feature, cfg.lookahead_feature) != (self.time_feature, self.lookahead_feature):
            obs = self.env.observation(self.time_feature, self.lookahead_feature)
        return masked_argmax(self.q_values(obs), info["action_mask"])


class QNetworkScheduler(LinearQScheduler):
    """A Q-network saved by :func:`save_q_network` as a ``schedcp eval`` plug-in. Option: ``model`` (``{seed}`` in it
    becomes the evaluation seed); the observation layout comes from the file."""

    name = "qnet"

    def __init__(self, model: str):
        net = load_q_network(model)
        self.model_path = str(model)
        self.layers = net["layers"]
        self.n_quantiles = max(int(net["quantiles"]), 1)
        self.obs_dim = int(self.layers[0][0].shape[1])
        out = int(self.layers[-1][0].shape[0])
        if out % self.n_quantiles:
            raise SchedcpError(f"{model}: {out} outputs are not a multiple of {self.n_quantiles} quantiles")
        self.num_actions = out // self.n_quantiles
        self.time_feature = bool(net["time_feature"])
        self.lookahead_feature = bool(net["lookahead_feature"])


def q_network_eval_command(root: str | Path, dataset: str, name: str, model: str | Path, seeds: int, compare: str,
                           bandwidth: str) -> list[str]:
    """The ``schedcp eval`` command line (``python -m schedcp_cli.cli eval ...``) comparing the Q-network files
    ``model`` (``{seed}`` in it: the evaluation seed) under the method name ``name`` with the methods of ``compare``
    (trained agents only where they exist); what the library examples run at the end."""
    import sys

    root = Path(root)
    learned = {k.default_agent for k in REWARD_KINDS.values()}  # a default agent only where it has been trained
    methods = [m for m in compare.split(",") if m and (m not in learned or DatasetDir(root, dataset).agent(m).is_dir())]
    return [sys.executable, "-m", "schedcp_cli.cli", "eval", "--cache", str(root), "--dataset", dataset,
            "--bandwidth", bandwidth, "--seeds", str(seeds),
            "--methods", ",".join([*methods, f"{name}=schedcp_cli.rl.plugins:QNetworkScheduler"]),
            "--method-option", f"{name}.model={model}"]
