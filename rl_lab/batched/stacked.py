"""R runs of any ``torch.nn.Module`` as one batched computation: parameters on a run axis.

An agent that trains R runs keeps R copies of one module's parameters in one
flat ``(R, P)`` tensor (:class:`StackedModule`): row k is run k, and each named
parameter is an ``(R, ...)`` view of its columns. Everything a training loop
needs is per run and batched over the run axis:

* **forward** for all runs at once: :func:`torch.func.functional_call` of the
  plain module under :func:`torch.vmap` over the run axis, PyTorch's model
  ensembling pattern (https://pytorch.org/tutorials/intermediate/ensembling.html),
  so any module written for one run (``forward(x_B...)``) runs R-wide;
* **gradients** (:meth:`StackedModule.value_and_grad`): autograd of the *sum*
  of the per-run losses with respect to the flat tensor, so row k of the
  gradient is exactly run k's own gradient (no 1/R, no cross terms);
* **init** from each run's own numpy generator (:meth:`StackedModule.init_flat`),
  so run k's numbers depend on its seed only, never on R, the device or torch's
  global RNG;
* **Adam** (:class:`StackedAdam`): R independent ``torch.optim.Adam`` with
  per-run step counts, step sizes and a step mask, bit for bit;
* **gradient clipping** per run (:func:`clip_grad_norm_`), as
  ``torch.nn.utils.clip_grad_norm_`` clips one run's gradients;
* **state**: run k as a plain ``module.state_dict()`` (:meth:`StackedModule.run_state_dict`)
  and the full batch (:meth:`StackedModule.batch_state_dict`, :meth:`StackedModule.flat_from_state`).

**Layout.** 2-d parameters are stored transposed, ``(R, in, out)`` for an
``nn.Linear`` weight: ``x W^T`` is then a plain batched matmul on contiguous
memory. :meth:`StackedModule.views` gives the stored layout,
:meth:`StackedModule.module_views` the module's own. Adam and clipping are
elementwise or sums, so the layout changes none of their numbers.

**Without vmap.** A module may compute all R runs itself: a method
``stacked_forward(p, x_R)`` on its stored-layout parameters (:func:`has_stacked_forward`;
rl-lab's :class:`~rl_lab.agents.networks.MLP` is a few ``baddbmm`` calls).
:meth:`StackedModule.batched_value_and_grad` then differentiates one loss over all
runs with plain autograd, modules without one going through ``vmap`` inside it; the
policy agents train this way (tested equal to the per-run ``vmap`` path).

:class:`ReluMLPStack` is a hand-written forward and backward for a plain ReLU
:class:`~rl_lab.agents.networks.MLP`/:class:`~rl_lab.agents.networks.QNetwork`
(one ``baddbmm`` per layer, no autograd graph); :func:`stack_module` picks it
for exactly those modules and the generic path for every other.
"""

from __future__ import annotations

import copy
from typing import Any, Callable, Mapping, Sequence

import numpy as np
import torch
from torch import nn

from rl_lab.agents.networks import MLP, QNetwork
from rl_lab.batched.compiled import in_graph
from rl_lab.config import ConfigError

ADAM_BETAS = (0.9, 0.999)  # torch.optim.Adam's defaults
# a multiple of every CPU vector width for float32 (AVX2 8, AVX-512 16, up to 2048-bit SVE 64); see adam_segments
ADAM_ALIGN = 64


def resolve_device(name: str) -> torch.device:
    """``agent.device`` as a torch device; cuda where torch finds none is a config error."""
    if name == "cuda" and not torch.cuda.is_available():
        raise ConfigError(
            "agent.device=cuda but torch finds no CUDA device "
            f"(torch {torch.__version__}, built {'with' if torch.version.cuda else 'without'} CUDA); "
            "use agent.device=cpu"
        )
    return torch.device(name)


def _numpy_init(owner: nn.Module, leaf: str) -> bool:
    """Parameters drawn in numpy as torch's default init: the weight and bias of
    ``nn.Linear`` and every ``nn.ConvNd``/``ConvTransposeNd``."""
    return isinstance(owner, (nn.Linear, nn.modules.conv._ConvNd)) and leaf in ("weight", "bias")


class StackedModule:
    """R runs' parameters of ``module`` in one flat ``(R, P)`` tensor (see the module docstring).

    ``module`` is the template (kept on the CPU for init and per-run state; a copy on
    ``device`` serves :meth:`forward`). Its buffers (constants) are shared by all runs;
    modules that update buffers in their forward (BatchNorm's running statistics) and
    frozen parameters are refused, since neither would be per run.
    """

    hand = False  # the generic path (vmap + autograd); ReluMLPStack is the hand-written one

    def __init__(self, *, module: nn.Module, num_runs: int, device: torch.device | str = "cpu",
                 dtype: torch.dtype = torch.float32):
        for name, m in module.named_modules():
            if isinstance(m, nn.modules.batchnorm._BatchNorm):
                raise ValueError(f"{type(module).__name__}.{name} is a {type(m).__name__}: its running statistics "
                                 "are not per run; use nn.LayerNorm (per sample) instead")
        self.module = module.to("cpu")
        self.names, self.shapes, self.stored, self.offsets = [], [], [], [0]
        for name, p in module.named_parameters():
            if not p.requires_grad:
                raise ValueError(f"parameter {name!r} of {type(module).__name__} is frozen (requires_grad=False); "
                                 "register a constant as a buffer instead")
            self.names.append(name)
            self.shapes.append(tuple(p.shape))
            self.stored.append(tuple(p.shape[::-1]) if p.ndim == 2 else tuple(p.shape))
            self.offsets.append(self.offsets[-1] + p.numel())
        self.size = self.offsets[-1]
        self.num_runs = num_runs
        self.device, self.dtype = torch.device(device), dtype
        self._call_module = self.module if self.device.type == "cpu" else copy.deepcopy(self.module).to(self.device)

    @property
    def device_module(self) -> nn.Module:
        """The template on :attr:`device`, the one the forward passes call."""
        return self._call_module

    # ------------------------------------------------------------- layout
    def zeros(self) -> torch.Tensor:
        return torch.zeros(self.num_runs, self.size, device=self.device, dtype=self.dtype)

    def keep_views(self, *flats_RP: torch.Tensor) -> None:
        """Remember the :meth:`views` of tensors that change in place only (an agent's
        parameters, target and gradient buffer): building the views costs more than a
        small step's kernels, and a view of an in-place-updated tensor stays valid."""
        self._kept = getattr(self, "_kept", {})
        for flat in flats_RP:
            self._kept[id(flat)] = (flat, None)  # holding the tensor keeps its id unique

    @staticmethod
    def run_rows(p: Mapping[str, torch.Tensor], k: int, n: int) -> dict[str, torch.Tensor]:
        """Run k's parameters of the stored layout ``p`` as a stack of ``n`` identical runs
        (views, no copy): a forward on ``(n, 1, ...)`` inputs then computes each row as a batch
        of one, rounded as acting rounds it, where a batch of n rows is a matrix product that
        sums in another order (greedy evaluation side by side, rl_lab.runner)."""
        return {name: t[k].expand(n, *t.shape[1:]) for name, t in p.items()}

    def views(self, flat_RP: torch.Tensor) -> dict[str, torch.Tensor]:
        """Stored layout: 2-d parameters ``(R, in, out)``, the others ``(R, *shape)``
        (the same dict each call for a tensor given to :meth:`keep_views`; do not modify it)."""
        if in_graph():  # traced: views are free in a graph, and Dynamo cannot key a cache by id()
            return self._make_views(flat_RP)
        kept = getattr(self, "_kept", {}).get(id(flat_RP))
        if kept is not None and kept[0] is flat_RP:
            if kept[1] is None:
                kept = self._kept[id(flat_RP)] = (flat_RP, self._make_views(flat_RP))
            return kept[1]
        return self._make_views(flat_RP)

    def _make_views(self, flat_RP: torch.Tensor) -> dict[str, torch.Tensor]:
        R = flat_RP.shape[0]
        return {n: flat_RP[:, a:b].view(R, *s)
                for n, s, a, b in zip(self.names, self.stored, self.offsets[:-1], self.offsets[1:])}

    def module_views(self, flat_RP: torch.Tensor) -> dict[str, torch.Tensor]:
        """The module's layout (``nn.Linear``: weight ``(R, out, in)``), run axis first."""
        return self.to_module_layout(self.views(flat_RP))

    @staticmethod
    def to_module_layout(p: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        return {n: v.transpose(1, 2) if v.ndim == 3 else v for n, v in p.items()}

    # --------------------------------------------------------------- init
    def init_flat(self, rngs: Sequence[np.random.Generator]) -> torch.Tensor:
        """``(R, P)`` initial parameters, run k's from ``rngs[k]`` alone.

        Per run, in ``named_parameters()`` order: an ``nn.Linear``/``nn.ConvNd`` weight or
        bias is drawn from torch's default init, U(-1/sqrt(fan_in), 1/sqrt(fan_in))
        (``reset_parameters`` of those classes, https://pytorch.org/docs/stable/generated/torch.nn.Linear.html),
        in float64 numpy in stored order, then cast. Any other parameter's owning module
        (LayerNorm, Embedding, ...) is reset by its own ``reset_parameters()`` under
        ``torch.random.fork_rng()`` seeded by one draw from the run's generator (torch's
        global RNG is left as it was); if the top-level module defines ``reset_parameters``
        itself (a custom init), that is called for the whole module the same way. A
        parameter with neither is refused."""
        out = np.empty((len(rngs), self.size), dtype=np.float64)
        own = callable(getattr(self.module, "reset_parameters", None)) and not _numpy_init(self.module, "weight")
        for k, rng in enumerate(rngs):
            if own:
                self._torch_init(self.module, rng, out[k], self.names)
            else:
                self._init_run(rng, out[k])
        return torch.as_tensor(out, dtype=self.dtype, device=self.device)

    def _init_run(self, rng: np.random.Generator, row: np.ndarray) -> None:
        reset: set[str] = set()
        for n, a, b in zip(self.names, self.offsets[:-1], self.offsets[1:]):
            prefix, _, leaf = n.rpartition(".")
            owner = self.module.get_submodule(prefix)
            if _numpy_init(owner, leaf):
                fan_in, _ = nn.init._calculate_fan_in_and_fan_out(owner.weight)
                bound = 1.0 / np.sqrt(fan_in)
                row[a:b] = rng.uniform(-bound, bound, size=b - a)
            elif prefix not in reset:
                if not callable(getattr(owner, "reset_parameters", None)):
                    raise ValueError(f"parameter {n!r} of {type(self.module).__name__}: its module "
                                     f"{type(owner).__name__} has no reset_parameters(), so it cannot be initialised "
                                     "per run; give the network a reset_parameters() method")
                mine = [m for m in self.names if m.rpartition(".")[0] == prefix]
                self._torch_init(owner, rng, row, mine, prefix)
                reset.add(prefix)

    def _torch_init(self, owner: nn.Module, rng: np.random.Generator, row: np.ndarray, names: list[str],
                    prefix: str = "") -> None:
        seed = int(rng.integers(2**63 - 1))
        with torch.random.fork_rng(devices=[]), torch.no_grad():
            torch.manual_seed(seed)
            owner.reset_parameters()
            values = dict(owner.named_parameters(recurse=prefix == ""))
        for n in names:
            i = self.names.index(n)
            v = values[n if prefix == "" else n[len(prefix) + 1:]].detach().double()
            row[self.offsets[i]:self.offsets[i + 1]] = (v.T if v.ndim == 2 else v).reshape(-1).numpy()

    # ------------------------------------------------------------ compute
    def forward(self, p: Mapping[str, torch.Tensor], x_R: torch.Tensor) -> torch.Tensor:
        """Every run's module output on its own inputs: ``p`` from :meth:`views`, ``x_R``
        with the run axis first (``(R, B, ...)``, the module sees ``(B, ...)``)."""
        return torch.vmap(self._call)(self.to_module_layout(p), x_R)

    def _call(self, params: dict[str, torch.Tensor], x: torch.Tensor) -> torch.Tensor:
        return torch.func.functional_call(self._call_module, params, (x,))

    def apply(self, flat_RP: torch.Tensor, x_R: torch.Tensor) -> torch.Tensor:
        return self.forward(self.views(flat_RP), x_R)

    def run_forward(self, p: Mapping[str, torch.Tensor], x_R: torch.Tensor, part: str = "") -> Any:
        """Every run's output of the submodule ``part`` ("" for the whole module) on its
        own inputs, as a plain batched computation that autograd differentiates: the
        submodule's own ``stacked_forward`` where it has one (:func:`has_stacked_forward`),
        else ``vmap`` of ``functional_call``. ``p`` from :meth:`views` (the full module's)."""
        module = self._call_module.get_submodule(part) if part else self._call_module
        return stacked_call(module, sub_params(p, part), x_R)

    def batched_value_and_grad(self, flat_RP: torch.Tensor, loss_fn: Callable[..., Any], *args_R: torch.Tensor,
                               grad_RP: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor, dict]:
        """Every run's loss and gradient from one computation over all runs: ``loss_fn(net,
        *args_R)`` gets ``net(x_R)`` (:meth:`run_forward`, every run at once) and the full
        ``(R, ...)`` arguments, and returns the ``(R,)`` losses, reducing over the batch
        axes only. Runs share no parameter, so autograd of the *sum* gives each row its
        own run's gradient, as :meth:`value_and_grad` does without ``vmap``'s per-run
        graph: the fast path for the policy agents (a module with ``stacked_forward``
        runs as a few batched matmuls). ``loss_fn`` may also return a dict with the losses
        under ``"loss"`` and other ``(R,)`` terms, which come back (detached) as the third item."""
        # one leaf per parameter (a view of the flat row, no copy): autograd of a slice of one flat
        # leaf would build and sum a full (R, P) gradient per parameter
        p = {n: v.detach().requires_grad_(True) for n, v in self.views(flat_RP).items()}
        out = loss_fn(lambda x: self.run_forward(p, x), *args_R)
        terms = dict(out) if isinstance(out, Mapping) else {"loss": out}
        grads = torch.autograd.grad(terms["loss"].sum(), list(p.values()), allow_unused=True)
        grad_RP = torch.empty_like(flat_RP) if grad_RP is None else grad_RP
        for view, g in zip(self.views(grad_RP).values(), grads):
            if g is None:  # a parameter the loss does not use: zero, as value_and_grad gives it
                view.zero_()
            else:
                view.copy_(g)
        return terms["loss"].detach(), grad_RP, {k: v.detach() for k, v in terms.items()}

    def value_and_grad(self, flat_RP: torch.Tensor, loss_fn: Callable[..., torch.Tensor], *args_R: torch.Tensor,
                       grad_RP: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """Every run's loss and its gradient, each run on its own: ``loss_fn(net, *args)``
        is one run's scalar loss, where ``net(x)`` is the module with that run's
        parameters and ``args`` are that run's slices of ``args_R`` (run axis first).
        Returns the losses ``(R,)`` and the gradients ``(R, P)`` (written into ``grad_RP``
        when given), from ``torch.func.vmap(torch.func.grad_and_value(...))``
        (https://pytorch.org/docs/stable/func.html). A parameter the loss does not use
        gets a zero gradient (and still takes an Adam step, as one whose ``.grad`` is a
        zero tensor does in ``torch.optim.Adam``)."""
        def one_run(params: dict[str, torch.Tensor], *args: torch.Tensor) -> torch.Tensor:
            return loss_fn(lambda *xs: torch.func.functional_call(self._call_module, params, xs), *args)

        g, loss_R = torch.vmap(torch.func.grad_and_value(one_run))(self.module_views(flat_RP.detach()), *args_R)
        grad_RP = torch.empty_like(flat_RP) if grad_RP is None else grad_RP
        for name, view in self.module_views(grad_RP).items():
            view.copy_(g[name])
        return loss_R, grad_RP

    # -------------------------------------------------------------- state
    def run_state_dict(self, flat_RP: torch.Tensor, k: int) -> dict[str, torch.Tensor]:
        """Run k as the template's own ``state_dict()`` (its buffers included): CPU tensors
        that ``module.load_state_dict`` accepts and ``torch.load(weights_only=True)`` reads."""
        views = self.module_views(flat_RP[k : k + 1])
        out = {}
        for name, value in self.module.state_dict().items():
            v = views[name][0] if name in views else value
            out[name] = v.detach().to("cpu", copy=True).contiguous()
        return out

    def run_module(self, flat_RP: torch.Tensor, k: int) -> nn.Module:
        """Run k as a plain module (a CPU copy of the template), e.g. to deploy or export."""
        net = copy.deepcopy(self.module)
        net.load_state_dict(self.run_state_dict(flat_RP, k))
        return net

    def batch_state_dict(self, flat_RP: torch.Tensor, prefix: str = "") -> dict[str, torch.Tensor]:
        """Every run's parameters in the module's layout, run axis first, as CPU tensors
        under ``prefix + name``; :meth:`flat_from_state` reads them back bit for bit."""
        return {prefix + n: v.detach().to("cpu", copy=True).contiguous() for n, v in self.module_views(flat_RP).items()}

    def flat_from_state(self, state: Mapping[str, Any], prefix: str = "") -> torch.Tensor | None:
        """The ``(R, P)`` tensor of :meth:`batch_state_dict`'s entries (torch or numpy);
        None if any is missing; a clear error for a wrong shape."""
        keys = [prefix + n for n in self.names]
        if not all(k in state for k in keys):
            return None
        parts = []
        for key, n, shape in zip(keys, self.names, self.shapes):
            t = torch.as_tensor(state[key], dtype=self.dtype)
            if tuple(t.shape) != (self.num_runs, *shape):
                raise ValueError(f"{key} has shape {tuple(t.shape)}, expected {(self.num_runs, *shape)} "
                                 f"({self.num_runs} runs of parameter {n!r})")
            parts.append((t.transpose(1, 2) if t.ndim == 3 else t).reshape(self.num_runs, -1))
        return torch.cat(parts, dim=1).to(self.device)

    def argmax_rows(self, flat_RP: torch.Tensor, k: int, x_NI: Any) -> np.ndarray:
        """Run k's output argmax at N inputs, each row computed as for that input alone (a
        greedy action that cannot depend on the batch it is in): only the hand-written ReLU MLP
        (:meth:`ReluMLPStack.forward_rows`) does that."""
        if not self.hand:
            raise NotImplementedError("greedy rows need the hand-written ReLU MLP path (agent.backprop=auto)")
        x = torch.as_tensor(np.asarray(x_NI, dtype=np.float32), device=self.device)
        with torch.no_grad():
            return self.forward_rows(self.views(flat_RP), k, x.reshape(x.shape[0], -1)).argmax(dim=-1).cpu().numpy()

    def named_state(self, flats: Mapping[str, torch.Tensor]) -> dict[str, torch.Tensor]:
        """:meth:`batch_state_dict` of several ``(R, P)`` tensors (online weights, a target, an
        optimizer's moments), each under its prefix."""
        return {key: v for prefix, flat in flats.items() for key, v in self.batch_state_dict(flat, prefix).items()}

    def load_named_state(self, state: Mapping[str, Any], flats: Mapping[str, torch.Tensor], *, what: str,
                         required: str = "", defaults: Mapping[str, str] | None = None) -> None:
        """Reads :meth:`named_state`'s entries back into ``flats`` in place, bit for bit. The
        ``required`` prefix's entries must be there (a ValueError naming them for ``what``); a
        missing prefix takes the one named in ``defaults`` (a target its online weights), or
        else keeps its tensor as it is (so weights alone load)."""
        loaded = {prefix: self.flat_from_state(state, prefix) for prefix in flats}
        if loaded[required] is None:
            raise ValueError(f"not a {what} state: needs the entries {', '.join(required + n for n in self.names)}")
        defaults = defaults or {}
        for prefix, flat in flats.items():
            got = loaded[prefix]
            if got is None and prefix in defaults:
                got = loaded[defaults[prefix]]
            if got is not None:
                flat.copy_(got)


class ReluMLPStack(StackedModule):
    """:class:`StackedModule` of a plain ReLU :class:`MLP`/:class:`QNetwork` (dueling or
    not) with its forward and backward written out: one ``baddbmm`` per layer on the
    stored layout, and the gradients written straight into the flat buffer, with none of
    autograd's graph bookkeeping. :func:`stack_module` uses it for exactly those modules."""

    hand = True

    def __init__(self, *, module: nn.Module, num_runs: int, device: torch.device | str = "cpu",
                 dtype: torch.dtype = torch.float32):
        if not hand_path_applies(module):
            raise ValueError(f"ReluMLPStack needs a ReLU MLP or QNetwork, got {type(module).__name__}")
        super().__init__(module=module, num_runs=num_runs, device=device, dtype=dtype)
        self.n_trunk = len(module.trunk)
        self.dueling = getattr(module, "dueling", False)

    @staticmethod
    def _linear(x_RBI: torch.Tensor, wt_RIO: torch.Tensor, b_RO: torch.Tensor) -> torch.Tensor:
        # x W^T + b for every run: (R, B, I) @ (R, I, O) + (R, 1, O)
        return torch.baddbmm(b_RO.unsqueeze(1), x_RBI, wt_RIO)

    def _heads(self, p: Mapping[str, torch.Tensor], h: torch.Tensor) -> torch.Tensor:
        if self.dueling:
            v = self._linear(h, p["value.weight"], p["value.bias"])
            adv = self._linear(h, p["advantage.weight"], p["advantage.bias"])
            return v + adv - adv.mean(dim=-1, keepdim=True)
        return self._linear(h, p["head.weight"], p["head.bias"])

    def forward(self, p: Mapping[str, torch.Tensor], x_RBI: torch.Tensor) -> torch.Tensor:
        """Outputs ``(R, B, O)`` from stored-layout params; mirrors the module's forward."""
        h = x_RBI
        for i in range(self.n_trunk):
            h = torch.relu(self._linear(h, p[f"trunk.{i}.weight"], p[f"trunk.{i}.bias"]))
        return self._heads(p, h)

    def forward_rows(self, p: Mapping[str, torch.Tensor], k: int, x_NI: torch.Tensor) -> torch.Tensor:
        """Run k's outputs ``(N, O)`` at N inputs, each row rounded exactly as :meth:`forward`
        rounds a batch of one row (B = 1, as when acting). A batch of several rows is a
        matrix product, whose kernel sums in another order than the matrix-vector product
        of one row; here the rows are N products of one row each (run k's weights expanded
        over N without a copy, so ``baddbmm`` runs N matrix-vector products)."""
        return self.forward(self.run_rows(p, k, x_NI.shape[0]), x_NI.unsqueeze(1))[:, 0]

    def forward_cached(self, p: Mapping[str, torch.Tensor], x_RBI: torch.Tensor):
        """:meth:`forward` keeping the trunk activations for :meth:`backward`."""
        hs = [x_RBI]
        for i in range(self.n_trunk):
            hs.append(torch.relu(self._linear(hs[-1], p[f"trunk.{i}.weight"], p[f"trunk.{i}.bias"])))
        return self._heads(p, hs[-1]), hs

    def backward_into(self, p: Mapping[str, torch.Tensor], hs: list[torch.Tensor], dq_RBA: torch.Tensor,
                      grad_RP: torch.Tensor) -> None:
        """:meth:`backward` into the flat gradient ``grad_RP``. In a compiled graph the layers'
        gradients are concatenated and copied in once: written each into its slice of a graph
        input, they became one masked gather over the whole row, a slower kernel."""
        if not in_graph():
            return self.backward(p, hs, dq_RBA, self.views(grad_RP))
        g: dict[str, torch.Tensor] = {}
        self.backward(p, hs, dq_RBA, g)
        grad_RP.copy_(torch.cat([g[n].reshape(grad_RP.shape[0], -1) for n in self.names], dim=1))

    def backward(self, p: Mapping[str, torch.Tensor], hs: list[torch.Tensor], dq_RBA: torch.Tensor,
                 g: dict[str, torch.Tensor]) -> None:
        """Backpropagation by hand through :meth:`forward_cached`, each run on its own:
        writes dL/dparam into the stored-layout views ``g`` (for z = h W + b:
        dW = h^T dz, db = sum_batch dz, dh = dz W^T; ReLU passes dz where h > 0)."""
        h = hs[-1]
        if self.dueling:
            # Q = V + A - mean_a A: dV = sum_a dQ, dA = dQ - mean_a dQ
            dv = dq_RBA.sum(dim=-1, keepdim=True)
            dadv = dq_RBA - dq_RBA.mean(dim=-1, keepdim=True)
            heads = (("value", dv), ("advantage", dadv))
        else:
            heads = (("head", dq_RBA),)
        dh = None
        for name, d in heads:
            _write_grads(g, name, h, d)
            part = torch.bmm(d, p[f"{name}.weight"].transpose(1, 2))
            dh = part if dh is None else dh.add_(part)
        for i in reversed(range(self.n_trunk)):
            dz = torch.ops.aten.threshold_backward(dh, hs[i + 1], 0.0)  # dh where h > 0, else 0 (ReLU')
            _write_grads(g, f"trunk.{i}", hs[i], dz)
            if i > 0:
                dh = torch.bmm(dz, p[f"trunk.{i}.weight"].transpose(1, 2))


def _write_grads(g: dict[str, torch.Tensor], layer: str, h_RBI: torch.Tensor, dz_RBO: torch.Tensor) -> None:
    """A linear layer's dW = h^T dz and db = sum_batch dz into the views ``g``, or in a compiled
    graph as new entries of ``g`` (Dynamo traces no ``out=``; :meth:`ReluMLPStack.backward_into`)."""
    if in_graph():
        g[f"{layer}.weight"], g[f"{layer}.bias"] = torch.bmm(h_RBI.transpose(1, 2), dz_RBO), dz_RBO.sum(dim=1)
        return
    torch.bmm(h_RBI.transpose(1, 2), dz_RBO, out=g[f"{layer}.weight"])
    torch.sum(dz_RBO, dim=1, out=g[f"{layer}.bias"])


def has_stacked_forward(module: nn.Module) -> bool:
    """Whether ``module`` computes R runs at once itself: a method
    ``stacked_forward(p, x_R)`` (``p``: its parameters in the stored layout, run axis
    first; ``x_R``: ``(R, B, ...)``) defined by the same class as its ``forward``, so a
    subclass that changes ``forward`` alone falls back to ``vmap`` instead of running
    its parent's computation. A user's module may define one to skip ``vmap``."""
    def owner(name: str) -> type | None:
        return next((c for c in type(module).__mro__ if name in vars(c)), None)

    return owner("stacked_forward") is not None and owner("stacked_forward") is owner("forward")


def sub_params(p: Mapping[str, torch.Tensor], part: str) -> dict[str, torch.Tensor]:
    """The entries of ``p`` under the submodule ``part``, named relative to it."""
    if not part:
        return dict(p)
    prefix = part + "."
    return {n[len(prefix):]: v for n, v in p.items() if n.startswith(prefix)}


def stacked_call(module: nn.Module, p: Mapping[str, torch.Tensor], x_R: torch.Tensor) -> Any:
    """``module`` with R runs' stored-layout parameters ``p`` on ``x_R`` (run axis first):
    its ``stacked_forward`` where :func:`has_stacked_forward`, else ``vmap`` of
    ``functional_call`` on the module layout (the ensembling pattern)."""
    if has_stacked_forward(module):
        return module.stacked_forward(p, x_R)
    call = lambda params, x: torch.func.functional_call(module, params, (x,))  # noqa: E731
    return torch.vmap(call)(StackedModule.to_module_layout(p), x_R)


def hand_path_applies(module: nn.Module) -> bool:
    """Exactly rl-lab's MLP or QNetwork (not a subclass, which may change ``forward``) with ReLU."""
    return type(module) in (MLP, QNetwork) and module.activation == "relu"


def stack_module(module: nn.Module, *, num_runs: int, device: torch.device | str = "cpu",
                 backprop: str = "auto") -> StackedModule:
    """The stack for ``module``: :class:`ReluMLPStack` when ``backprop="auto"`` and
    :func:`hand_path_applies`, else the generic :class:`StackedModule` (``"autograd"``)."""
    if backprop not in ("auto", "autograd"):
        raise ValueError(f"backprop must be 'auto' or 'autograd', got {backprop!r}")
    cls = ReluMLPStack if backprop == "auto" and hand_path_applies(module) else StackedModule
    return cls(module=module, num_runs=num_runs, device=device)


class StackedAdam:
    """R independent Adams (Kingma and Ba 2015, https://arxiv.org/abs/1412.6980, as
    ``torch.optim.Adam`` implements it) on the rows of ``(R, P)`` tensors: ``params``,
    ``grads``, the moments ``exp_avg`` and ``exp_avg_sq``, and the step counts ``steps``
    ``(R,)`` (float32, as torch keeps ``state["step"]``); ``offsets`` are the parameter
    boundaries within a row (:attr:`StackedModule.offsets`, see :func:`adam_segments`).

    Adam's state is elementwise, so one row per run is R optimizers as long as each run
    has its own step count (bias corrections) and runs that do not step are left out.
    ``fused=True`` (the default where torch has the kernel) calls ``torch._fused_adam_``
    on each stepping run's row, the kernel of ``torch.optim.Adam(fused=True)``, one call
    per distinct step size; ``fused=False`` applies the operations of torch's default
    single-tensor Adam (``foreach=False``) row by row. Each is bit for bit the matching
    ``torch.optim.Adam`` (tested), with one caveat for the fused kernel: it rounds the
    last ``numel % vector width`` elements of a tensor differently (scalar code), and a
    2-d parameter is stored transposed, so for a 2-d parameter whose size is neither a
    multiple of the CPU's float32 vector width (8 or 16) nor one more, those few
    elements can differ in the last bit. The tensors may be in shared memory: a helper process
    stepping other rows of the same tensors (rl_lab/batched/workers.py) is independent.
    """

    def __init__(self, *, params: torch.Tensor, grads: torch.Tensor, exp_avg: torch.Tensor,
                 exp_avg_sq: torch.Tensor, steps: torch.Tensor, offsets: Sequence[int],
                 betas: tuple[float, float] = ADAM_BETAS, eps: float = 1e-8):
        self.params, self.grads, self.exp_avg, self.exp_avg_sq, self.steps = params, grads, exp_avg, exp_avg_sq, steps
        self.betas, self.eps = betas, eps
        self.fused = hasattr(torch, "_fused_adam_")
        self.segments = adam_segments(offsets)
        # per run, its row cut into segments (views); every segment of run k shares run k's step count
        self._rows = [[[t[k, a:b] for a, b in self.segments] for k in range(params.shape[0])]
                      for t in (params, grads, exp_avg, exp_avg_sq)]
        self._rows.append([[steps[k]] * len(self.segments) for k in range(params.shape[0])])

    def step(self, step_R: np.ndarray, lr_R: np.ndarray | float, t_R: np.ndarray | None = None,
             lo: int = 0, hi: int | None = None) -> None:
        """One Adam step of the runs in ``[lo, hi)`` where ``step_R`` (bool ``(R,)``), at
        step sizes ``lr_R`` (``(R,)`` or one float); the others keep their parameters,
        moments and step counts bit for bit. ``t_R``: each run's step count after this
        step (written into ``steps`` for the stepping runs); None adds 1 to theirs."""
        hi = self.params.shape[0] if hi is None else hi
        idx = lo + np.flatnonzero(np.asarray(step_R)[lo:hi])
        if idx.size == 0:
            return
        lr_R = np.broadcast_to(np.asarray(lr_R, dtype=np.float64), (self.params.shape[0],))
        sel = torch.as_tensor(idx, device=self.steps.device)
        if t_R is None:
            self.steps.index_add_(0, sel, torch.ones(idx.size, dtype=self.steps.dtype, device=self.steps.device))
        else:
            self.steps.index_copy_(0, sel, torch.as_tensor(np.asarray(t_R)[idx], dtype=self.steps.dtype,
                                                         device=self.steps.device))
        (self._fused if self.fused else self._single_tensor)(idx, lr_R)

    def _fused(self, idx: np.ndarray, lr_R: np.ndarray) -> None:
        b1, b2 = self.betas
        values = lr_R[idx]
        groups = [idx] if (values == values[0]).all() else [idx[values == v] for v in np.unique(values)]
        for g in groups:
            p, grad, m, v, t = ([seg for k in g for seg in rows[k]] for rows in self._rows)
            torch._fused_adam_(p, grad, m, v, [], t, amsgrad=False, lr=float(lr_R[g[0]]), beta1=b1, beta2=b2,
                               weight_decay=0.0, eps=self.eps, maximize=False)

    def _single_tensor(self, idx: np.ndarray, lr_R: np.ndarray) -> None:
        # the operations of torch.optim.adam._single_tensor_adam (no weight decay, amsgrad or maximize)
        b1, b2 = self.betas
        t_all = self.steps.cpu().numpy()
        for k in idx:
            t = float(t_all[k])
            step_size = float(lr_R[k]) / (1 - b1**t)
            bias_correction2_sqrt = (1 - b2**t) ** 0.5
            for p, grad, m, v in zip(*(rows[k] for rows in self._rows[:4])):
                m.lerp_(grad, 1 - b1)
                v.mul_(b2).addcmul_(grad, grad, value=1 - b2)
                denom = (v.sqrt() / bias_correction2_sqrt).add_(self.eps)
                p.addcdiv_(m, denom, value=-step_size)


def adam_segments(offsets: Sequence[int], align: int = ADAM_ALIGN) -> list[tuple[int, int]]:
    """Column ranges of a row that Adam's fused kernel is called on, cut at the parameter
    boundaries ``offsets`` after each parameter whose size is not a multiple of ``align``.

    Torch's fused CPU kernel computes the last ``numel % vector width`` elements of each
    tensor with scalar instructions, which round differently from its vector lanes; one
    call per parameter (as ``torch.optim.Adam(fused=True)`` makes) puts those elements
    at each parameter's end. Parameters whose size is a multiple of every vector width
    have no such tail, so they are merged with the next: the same numbers, fewer tensors.

    >>> adam_segments([0, 512, 640, 642, 900])
    [(0, 642), (642, 900)]
    """
    segments, start = [], offsets[0]
    for a, b in zip(offsets[:-1], offsets[1:]):
        if (b - a) % align or b == offsets[-1]:
            segments.append((start, b))
            start = b
    return segments


def clip_grad_norm_(stack: StackedModule, grad_RP: torch.Tensor, max_norm: float) -> torch.Tensor:
    """Clips each run's gradient row on its own, as ``torch.nn.utils.clip_grad_norm_``
    clips one run's parameters (https://pytorch.org/docs/stable/generated/torch.nn.utils.clip_grad_norm_.html):
    the 2-norm of the per-parameter 2-norms, then ``g <- g min(max_norm / (norm + 1e-6), 1)``.
    Returns the per-run norms ``(R,)`` before clipping.

    Each parameter's norms, one per run, come from one reduction over its ``(R, n)`` rows in
    the module's layout, and the total from one over the ``(R, parameters)`` norms: each
    reduces every run's contiguous row on its own, in a handful of calls instead of one per
    run and parameter. On one torch thread (the policy agents' default) that is the same bits
    as the per-tensor ``torch._foreach_norm`` that clip_grad_norm_ calls (tested against it);
    with several threads torch may split a long reduction between them in either form, and
    the two can then round differently."""
    R = grad_RP.shape[0]
    norms_RN = torch.stack([torch.linalg.vector_norm(v.contiguous().view(R, -1), dim=1)
                            for v in stack.module_views(grad_RP).values()], dim=1)
    total_R = torch.linalg.vector_norm(norms_RN, dim=1)
    coef_R = torch.clamp(max_norm / (total_R + 1e-6), max=1.0)
    grad_RP.mul_(coef_R.unsqueeze(1))
    return total_R
