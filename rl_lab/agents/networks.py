"""Networks as ordinary ``torch.nn.Module`` s (one run, one network), and building them from config.

The network's author writes a plain module for one run: ``forward`` maps a
batch of flattened observations ``(B, n_inputs)`` to ``(B, n_outputs)``.
Running R of them at once is the agent's business
(:class:`rl_lab.batched.stacked.StackedModule` stacks the parameters of R
copies on a leading run axis). An agent chooses its network in config through
a Hydra ``_target_`` mapping (``agent.network``) and fills in the sizes it
knows, ``n_inputs`` and ``n_outputs``, with :func:`build_network`; any
importable module class (or a function returning a module) works, with no
change to rl-lab.
"""

from __future__ import annotations

from typing import Any, Callable, Mapping, Sequence

import torch
from torch import nn

from rl_lab.batched.heads import stacked_head
from rl_lab.config import ConfigError

# activation names of MLP/QNetwork -> torch's module classes (https://pytorch.org/docs/stable/nn.html#non-linear-activations-weighted-sum-nonlinearity)
ACTIVATIONS: dict[str, Callable[[], nn.Module]] = {
    "relu": nn.ReLU, "tanh": nn.Tanh, "elu": nn.ELU, "gelu": nn.GELU, "silu": nn.SiLU,
    "leaky_relu": nn.LeakyReLU, "sigmoid": nn.Sigmoid,
}


def activation_module(name: str) -> nn.Module:
    """``nn.ReLU()`` for ``"relu"`` and so on (:data:`ACTIVATIONS`); a clear error otherwise.

    >>> activation_module("tanh")
    Tanh()
    """
    if name not in ACTIVATIONS:
        raise ValueError(f"unknown activation {name!r}; known: {', '.join(ACTIVATIONS)}")
    return ACTIVATIONS[name]()


def _trunk(n_inputs: int, hidden: Sequence[int]) -> nn.ModuleList:
    sizes = [n_inputs, *hidden]
    return nn.ModuleList(nn.Linear(i, o) for i, o in zip(sizes[:-1], sizes[1:]))


class MLP(nn.Module):
    """A multilayer perceptron: ``Linear`` layers of widths ``hidden`` with ``activation``
    after each, then a linear ``head`` of ``n_outputs``. Parameters are named
    ``trunk.<i>.weight``/``.bias`` and ``head.weight``/``.bias``.

    >>> MLP(4, 2, hidden=[8], activation="relu")(torch.zeros(5, 4)).shape
    torch.Size([5, 2])
    """

    def __init__(self, n_inputs: int, n_outputs: int, hidden: Sequence[int] = (64, 64), activation: str = "tanh"):
        super().__init__()
        self.trunk = _trunk(n_inputs, hidden)
        self.activation = activation
        self.act = activation_module(activation)
        self.head = nn.Linear(([n_inputs, *hidden])[-1], n_outputs)

    def features(self, x: torch.Tensor) -> torch.Tensor:
        for layer in self.trunk:
            x = self.act(layer(x))
        return x

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        return self.head(self.features(x))

    def stacked_forward(self, p: Mapping[str, torch.Tensor], x_RBI: torch.Tensor) -> torch.Tensor:
        """R runs at once (:func:`rl_lab.batched.stacked.has_stacked_forward`): ``p`` holds
        each layer's weight as ``(R, in, out)`` and bias ``(R, out)``, so a layer is one
        ``baddbmm``; the same numbers as :meth:`forward` per run, without ``vmap``."""
        h = x_RBI
        for i in range(len(self.trunk)):
            h = self.act.forward(torch.baddbmm(p[f"trunk.{i}.bias"].unsqueeze(1), h, p[f"trunk.{i}.weight"]))
        return stacked_head(h, p["head.weight"], p["head.bias"])


class QNetwork(MLP):
    """MLP Q(s, .): the CartPole article's DQN is ``QNetwork(4, 2, [128, 128])``, the same
    module (and parameter names) as ``MLP(4, 2, [128, 128], "relu")``.

    With ``dueling=True`` the head is Wang et al.'s ("Dueling Network
    Architectures for Deep Reinforcement Learning", 2016,
    https://arxiv.org/abs/1511.06581; also sec. 16 of the overview
    "Reinforcement Learning: An Evolution from Games to Real-World Impact"):
    Q(s, a) = V(s) + A(s, a) - mean_a' A(s, a'), with the linear heads ``value``
    (1 output) and ``advantage`` (one per action) in place of ``head``.
    """

    def __init__(self, n_inputs: int, n_actions: int, hidden: Sequence[int] = (128, 128), dueling: bool = False,
                 activation: str = "relu"):
        super().__init__(n_inputs, n_actions, hidden, activation)
        self.dueling = dueling
        if dueling:
            width = self.head.in_features
            del self.head  # registration order (trunk, value, advantage) is the parameter order
            self.value = nn.Linear(width, 1)
            self.advantage = nn.Linear(width, n_actions)

    def forward(self, x: torch.Tensor) -> torch.Tensor:
        x = self.features(x)
        if self.dueling:
            adv = self.advantage(x)
            return self.value(x) + adv - adv.mean(dim=-1, keepdim=True)
        return self.head(x)


def dueling_mlp(*, n_inputs: int, n_outputs: int, **mlp_args: Any) -> QNetwork:
    """The dueling :class:`QNetwork` on the trunk ``MLP(n_inputs, n_outputs, **mlp_args)`` would have."""
    return QNetwork(n_inputs, n_outputs, dueling=True, **mlp_args)


class NetworkError(ConfigError):
    """A network spec that does not build: one line naming the config key (the CLI prints it
    as ``rl-lab: error: ...``, before any training)."""


def network_target(spec: Mapping[str, Any], key: str = "agent.network") -> str:
    target = spec.get("_target_") if isinstance(spec, Mapping) else None
    if not isinstance(target, str) or not target:
        raise NetworkError(f"{key} needs a _target_ (an importable torch.nn.Module class, e.g. "
                           f"{key}._target_=rl_lab.agents.networks.MLP), got {dict(spec) if isinstance(spec, Mapping) else spec!r}")
    return target


def build_network(spec: Mapping[str, Any], *, n_inputs: int, n_outputs: int, key: str = "agent.network") -> nn.Module:
    """``hydra.utils.instantiate(spec, n_inputs=..., n_outputs=...)`` (lists and dicts passed
    as plain Python, ``_convert_="all"``), refusing in one line that names ``key`` a spec
    without ``_target_``, a target that does not import, one that does not accept those
    arguments, and one that does not return an ``nn.Module``.

    >>> build_network({"_target_": "rl_lab.agents.networks.MLP", "hidden": [8]}, n_inputs=3, n_outputs=2).head
    Linear(in_features=8, out_features=2, bias=True)
    >>> try:
    ...     build_network({"_target_": "rl_lab.agents.networks.MLP", "widths": [8]}, n_inputs=3, n_outputs=2)
    ... except NetworkError as exc:
    ...     print(exc)
    agent.network: rl_lab.agents.networks.MLP(n_inputs=3, n_outputs=2, widths=[8]) failed: TypeError: MLP.__init__() got an unexpected keyword argument 'widths'
    """
    from hydra.errors import InstantiationException
    from hydra.utils import instantiate

    target = network_target(spec, key)
    args = {k: v for k, v in dict(spec).items() if not k.startswith("_")}
    call = f"{target}({', '.join(f'{k}={v!r}' for k, v in {'n_inputs': n_inputs, 'n_outputs': n_outputs, **args}.items())})"
    try:
        module = instantiate(dict(spec), n_inputs=n_inputs, n_outputs=n_outputs, _convert_="all")
    except InstantiationException as exc:
        cause = exc.__cause__ if exc.__cause__ is not None else exc
        text = " ".join(str(cause).split()) if exc.__cause__ is not None else " ".join(str(exc).split(", set env var")[0].split())
        raise NetworkError(f"{key}: {call} failed: {type(cause).__name__}: {text}") from exc
    except Exception as exc:  # noqa: BLE001 - the user's module raised: name the key, keep the cause
        raise NetworkError(f"{key}: {call} failed: {type(exc).__name__}: {' '.join(str(exc).split())}") from exc
    if not isinstance(module, nn.Module):
        raise NetworkError(f"{key}: {call} returned {type(module).__name__}, not a torch.nn.Module")
    return module


def q_network(spec: dict[str, Any], n_inputs: int, n_actions: int, *, dueling: bool = False) -> nn.Module:
    """Run 0's Q-network: ``spec`` (``agent.network``) built with ``n_inputs``, ``n_outputs=n_actions``.
    With ``dueling`` the network must be rl-lab's MLP, whose trunk then gets the dueling heads
    (:class:`QNetwork`); a module of one's own that wants a dueling head has it in its forward."""
    if not dueling:
        return build_network(spec, n_inputs=n_inputs, n_outputs=n_actions)
    target = network_target(spec)
    if target not in (f"{__name__}.MLP", f"{__name__}.QNetwork"):
        raise NetworkError(f"agent.dueling=true puts the dueling head on rl_lab.agents.networks.MLP; "
                           f"agent.network._target_={target}: give that module its own dueling head (forward returns Q)")
    args = {k: v for k, v in spec.items() if not k.startswith("_")}
    return build_network({**args, "_target_": f"{__name__}.dueling_mlp"}, n_inputs=n_inputs, n_outputs=n_actions)
