"""The batched layer (rl_lab/batched/stacked.py): R runs of any nn.Module against R plain
modules with R plain torch.optim.Adam, per-run init, clipping and state, and the
hand-written ReLU MLP path against the generic one."""

from __future__ import annotations

import copy

import numpy as np
import pytest
import torch
from torch import nn

from rl_lab.agents.networks import MLP, QNetwork, build_network
from rl_lab.batched.stacked import ReluMLPStack, StackedAdam, StackedModule, clip_grad_norm_, stack_module
from rl_lab.config import ConfigError

R = 3


pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py


class SmallConv(nn.Module):
    """A conv trunk on a 1 x 6 x 6 image given flat (B, 36), with a LayerNorm (reset_parameters init)."""

    def __init__(self, n_inputs: int = 36, n_outputs: int = 2):
        super().__init__()
        self.conv = nn.Conv2d(1, 3, kernel_size=3)
        self.norm = nn.LayerNorm(3 * 4 * 4)
        self.head = nn.Linear(3 * 4 * 4, n_outputs)

    def forward(self, x):
        h = torch.relu(self.conv(x.view(-1, 1, 6, 6))).flatten(1)
        return self.head(self.norm(h))


NETS = {
    "relu_mlp": lambda: MLP(4, 2, hidden=[16, 16], activation="relu"),
    "tanh_mlp": lambda: MLP(4, 2, hidden=[16, 8], activation="tanh"),
    "conv": lambda: SmallConv(),
}


def rngs(seeds):
    return [np.random.default_rng(s) for s in seeds]


def inputs(module, B, seed):
    n_in = 36 if isinstance(module, SmallConv) else 4
    g = torch.Generator().manual_seed(seed)
    return torch.randn(R, B, n_in, generator=g), torch.randn(R, B, 2, generator=g)


def plain_copies(stack, flat):
    return [stack.run_module(flat, k) for k in range(R)]


# ------------------------------------------------------------------ Adam
@pytest.mark.parametrize("net", sorted(NETS))
@pytest.mark.parametrize("fused", [True, False])
def test_stacked_adam_equals_separate_torch_adams_for_100_steps(net, fused):
    """Per-run step sizes (a linear decay per run), a per-run step mask: R StackedAdam rows
    == R torch.optim.Adam (fused=True for the fused kernel, the default single-tensor
    implementation otherwise), bit for bit, parameters, moments and step counts. Each
    plain Adam is fed its run's stacked gradient, so the optimizers alone are compared
    (the gradients themselves: the next test)."""
    stack = StackedModule(module=NETS[net](), num_runs=R)
    flat = stack.init_flat(rngs(range(R)))
    grad, m, v, t = stack.zeros(), stack.zeros(), stack.zeros(), torch.zeros(R)
    opt = StackedAdam(params=flat, grads=grad, exp_avg=m, exp_avg_sq=v, steps=t, offsets=stack.offsets)
    opt.fused = fused
    nets = plain_copies(stack, flat)
    torch_opts = [torch.optim.Adam(n.parameters(), lr=1e-2, fused=True if fused else None, foreach=False if not fused else None)
                  for n in nets]
    rng = np.random.default_rng(0)
    for step in range(100):
        x, y = inputs(stack.module, 8, step)
        loss_fn = lambda net_, x_, y_: (net_(x_) - y_).square().mean()  # noqa: E731
        stack.value_and_grad(flat, loss_fn, x, y, grad_RP=grad)
        mask = rng.random(R) < 0.8
        lr_R = 1e-2 * (1.0 - np.arange(R) * step / 300)  # each run its own step size
        opt.step(mask, lr_R)
        for k in np.flatnonzero(mask):
            torch_opts[k].param_groups[0]["lr"] = float(lr_R[k])
            for name, p in nets[k].named_parameters():
                p.grad = stack.module_views(grad)[name][k].clone(memory_format=torch.contiguous_format)
            torch_opts[k].step()
    for k in range(R):
        state = stack.run_state_dict(flat, k)
        for name, p in nets[k].named_parameters():
            assert torch.equal(state[name], p.detach()), (k, name)
            s = torch_opts[k].state[p]
            assert torch.equal(stack.module_views(m)[name][k], s["exp_avg"]), (k, name)
            assert torch.equal(stack.module_views(v)[name][k], s["exp_avg_sq"]), (k, name)
            assert t[k].item() == s["step"].item()
    assert len(set(t.tolist())) > 1  # the mask made the step counts differ


@pytest.mark.parametrize("net", sorted(NETS))
def test_value_and_grad_is_each_runs_own_autograd_gradient(net):
    """vmap's batched kernels (a conv becomes one grouped conv) round differently from one
    module's: equal to float32 rounding, no cross-run terms. The rounding is relative to the
    tensor's largest entry (a grouped conv sums its terms in another order, so a small entry
    can carry the error of a large sum; on some CPUs 1.2e-7 on an entry of 9e-4)."""
    stack = StackedModule(module=NETS[net](), num_runs=R)
    flat = stack.init_flat(rngs(range(R)))
    x, y = inputs(stack.module, 8, 0)
    loss_R, grad = stack.value_and_grad(flat, lambda n, x_, y_: (n(x_) - y_).square().mean(), x, y)
    for k, plain in enumerate(plain_copies(stack, flat)):
        loss = (plain(x[k]) - y[k]).square().mean()
        loss.backward()
        torch.testing.assert_close(loss_R[k], loss.detach(), rtol=1e-6, atol=0)
        for name, p in plain.named_parameters():
            scale = p.grad.abs().max().item()
            torch.testing.assert_close(stack.module_views(grad)[name][k], p.grad, rtol=1e-5, atol=1e-5 * scale)


def test_masked_runs_keep_everything_bit_for_bit():
    stack = StackedModule(module=NETS["tanh_mlp"](), num_runs=R)
    flat = stack.init_flat(rngs(range(R)))
    grad, m, v, t = torch.randn(R, stack.size), stack.zeros(), stack.zeros(), torch.zeros(R)
    opt = StackedAdam(params=flat, grads=grad, exp_avg=m, exp_avg_sq=v, steps=t, offsets=stack.offsets)
    opt.step(np.ones(R, bool), 1e-3)
    before = [x.clone() for x in (flat, m, v, t)]
    grad[1] = float("nan")  # a diverged run's gradient must not leak into its state when it does not step
    for fused in (True, False):
        opt.fused = fused
        opt.step(np.array([True, False, True]), np.full(R, 1e-3))
    for x, b in zip((flat, m, v, t), before):
        assert torch.equal(x[1], b[1]) and not torch.equal(x[0], b[0])
    assert t.tolist() == [3.0, 1.0, 3.0]


# ------------------------------------------------------------------ clipping
@pytest.mark.parametrize("net", sorted(NETS))
def test_per_run_clipping_equals_clip_grad_norm_per_run(net):
    stack = StackedModule(module=NETS[net](), num_runs=R)
    flat = stack.init_flat(rngs(range(R)))
    x, y = inputs(stack.module, 8, 0)
    w_R = torch.tensor([50.0, 1e-3, 50.0])  # run 1's loss is tiny: its norm stays under max_norm, unclipped
    _, grad = stack.value_and_grad(flat, lambda n, x_, y_, w: (n(x_) - y_).square().mean() * w, x, y, w_R)
    nets = plain_copies(stack, flat)
    norms = []
    for k, n in enumerate(nets):  # each plain module gets its run's gradient: clipping alone is compared
        for name, p in n.named_parameters():
            p.grad = stack.module_views(grad)[name][k].clone(memory_format=torch.contiguous_format)
        norms.append(torch.nn.utils.clip_grad_norm_(n.parameters(), max_norm=1.0).item())
    unclipped = grad.clone()
    total_R = clip_grad_norm_(stack, grad, 1.0)
    assert total_R.tolist() == norms
    assert norms[1] < 1.0 < min(norms[0], norms[2])
    assert torch.equal(grad[1], unclipped[1])
    for k, n in enumerate(nets):
        for name, p in n.named_parameters():
            assert torch.equal(stack.module_views(grad)[name][k], p.grad), (k, name)


@pytest.mark.parametrize("runs", [2, 20])
def test_batched_norms_equal_clip_grad_norm_of_each_run(runs):
    """The per-parameter norms are one reduction over all runs' rows: at the RL Zoo PPO's 64 x 64
    actor-critic sizes and at DQN's 2 x 128, each run's total equals torch's own clip_grad_norm_ on
    that run's plain module bit for bit, and so do the clipped gradients."""
    for module in (MLP(4, 2, hidden=[64, 64], activation="tanh"), MLP(4, 2, hidden=[128, 128], activation="relu")):
        stack = StackedModule(module=module, num_runs=runs)
        g = torch.Generator().manual_seed(runs)
        grad = torch.randn(runs, stack.size, generator=g) * torch.logspace(-3, 1, runs).unsqueeze(1)
        expected, clipped = [], []
        for k in range(runs):
            plain = copy.deepcopy(module)
            for name, p in plain.named_parameters():
                p.grad = stack.module_views(grad)[name][k].clone(memory_format=torch.contiguous_format)
            expected.append(torch.nn.utils.clip_grad_norm_(plain.parameters(), max_norm=0.5).item())
            clipped.append({name: p.grad for name, p in plain.named_parameters()})
        total_R = clip_grad_norm_(stack, grad, 0.5)
        assert total_R.tolist() == expected
        assert min(expected) < 0.5 < max(expected)  # some runs clipped, some not
        for k in range(runs):
            for name, view in stack.module_views(grad).items():
                assert torch.equal(view[k], clipped[k][name]), (runs, k, name)


# ------------------------------------------------------------------ init
@pytest.mark.parametrize("net", sorted(NETS))
def test_init_is_per_run_batch_invariant_and_reproducible(net):
    make = NETS[net]
    batch = StackedModule(module=make(), num_runs=3).init_flat(rngs([5, 6, 7]))
    alone = StackedModule(module=make(), num_runs=1).init_flat(rngs([6]))
    again = StackedModule(module=make(), num_runs=3).init_flat(rngs([5, 6, 7]))
    assert torch.equal(batch[1], alone[0]) and torch.equal(batch, again)
    assert not torch.equal(batch[0], batch[1])
    module = make()  # (its construction draws from torch's RNG; the stacked init must not)
    state = torch.random.get_rng_state()
    StackedModule(module=module, num_runs=2).init_flat(rngs([1, 2]))
    assert torch.equal(torch.random.get_rng_state(), state)  # torch's global RNG untouched


def test_linear_and_conv_init_is_torch_default_range_and_layernorm_its_own():
    stack = StackedModule(module=SmallConv(), num_runs=2)
    p = stack.module_views(stack.init_flat(rngs([0, 1])))
    bound_conv, bound_head = 1 / np.sqrt(1 * 3 * 3), 1 / np.sqrt(48)
    for name, bound in (("conv.weight", bound_conv), ("conv.bias", bound_conv), ("head.weight", bound_head)):
        assert 0.8 * bound < p[name].abs().max() <= bound, name
    assert torch.equal(p["norm.weight"], torch.ones(2, 48)) and torch.equal(p["norm.bias"], torch.zeros(2, 48))


def test_the_mlp_init_draws_exactly_dqns_numbers():
    """U(-1/sqrt(fan_in), 1/sqrt(fan_in)) per parameter in named_parameters() order, float64
    numpy in stored (2-d transposed) order, then cast: written out here once more."""
    stack = StackedModule(module=MLP(3, 2, hidden=[5]), num_runs=1)
    flat = stack.init_flat(rngs([9]))
    rng = np.random.default_rng(9)
    expected = np.concatenate([rng.uniform(-1 / np.sqrt(3), 1 / np.sqrt(3), 15), rng.uniform(-1 / np.sqrt(3), 1 / np.sqrt(3), 5),
                               rng.uniform(-1 / np.sqrt(5), 1 / np.sqrt(5), 10), rng.uniform(-1 / np.sqrt(5), 1 / np.sqrt(5), 2)])
    assert torch.equal(flat[0], torch.as_tensor(expected, dtype=torch.float32))
    w = stack.module_views(flat)["trunk.0.weight"][0]
    assert torch.equal(w, torch.as_tensor(expected[:15].reshape(3, 5).T, dtype=torch.float32))


def test_modules_that_cannot_be_stacked_are_refused_clearly():
    class Raw(nn.Module):
        def __init__(self):
            super().__init__()
            self.scale = nn.Parameter(torch.ones(2))

        def forward(self, x):
            return x * self.scale

    with pytest.raises(ValueError, match="no reset_parameters"):
        StackedModule(module=Raw(), num_runs=2).init_flat(rngs([0, 1]))
    with pytest.raises(ValueError, match="BatchNorm1d"):
        StackedModule(module=nn.Sequential(nn.Linear(2, 2), nn.BatchNorm1d(2)), num_runs=2)


def test_a_custom_reset_parameters_initialises_the_whole_module_per_run():
    class Ortho(nn.Module):
        def __init__(self):
            super().__init__()
            self.fc = nn.Linear(4, 4)

        def reset_parameters(self):
            nn.init.orthogonal_(self.fc.weight)
            nn.init.zeros_(self.fc.bias)

        def forward(self, x):
            return self.fc(x)

    flat = StackedModule(module=Ortho(), num_runs=2).init_flat(rngs([0, 1]))
    w = flat[:, :16].view(2, 4, 4)  # stored transposed: still orthogonal
    torch.testing.assert_close(w[0] @ w[0].T, torch.eye(4), atol=1e-5, rtol=0)
    assert not torch.equal(w[0], w[1]) and torch.equal(flat[:, 16:], torch.zeros(2, 4))
    assert torch.equal(StackedModule(module=Ortho(), num_runs=1).init_flat(rngs([1]))[0], flat[1])


# ------------------------------------------------------------------ forward, state
@pytest.mark.parametrize("net", sorted(NETS))
def test_run_state_dict_loads_into_a_plain_module_with_the_same_outputs(net, tmp_path):
    stack = StackedModule(module=NETS[net](), num_runs=R)
    flat = stack.init_flat(rngs(range(R)))
    x, _ = inputs(stack.module, 5, 0)
    out = stack.apply(flat, x)
    for k in range(R):
        path = tmp_path / f"run-{k}.pt"
        torch.save(stack.run_state_dict(flat, k), path)
        plain = NETS[net]()
        plain.load_state_dict(torch.load(path, weights_only=True))  # strict
        torch.testing.assert_close(plain(x[k]), out[k], rtol=1e-6, atol=1e-7)
    # the full batch round-trips bit for bit
    back = StackedModule(module=NETS[net](), num_runs=R).flat_from_state(stack.batch_state_dict(flat, "p."), "p.")
    assert torch.equal(back, flat)


@pytest.mark.parametrize("dueling", [False, True])
def test_hand_written_relu_path_equals_the_generic_path_on_a_fixed_batch(dueling):
    """Same parameters, same batch: outputs and gradients of ReluMLPStack (baddbmm by hand)
    and StackedModule (vmap + autograd) agree to float32 rounding (rtol 1e-6); without the
    dueling head they come out bit for bit equal on this CPU, which is not promised."""
    module = QNetwork(4, 3, [16, 16], dueling=dueling)
    hand, generic = ReluMLPStack(module=module, num_runs=R), StackedModule(module=copy.deepcopy(module), num_runs=R)
    flat = hand.init_flat(rngs(range(R)))
    assert torch.equal(flat, generic.init_flat(rngs(range(R))))
    g = torch.Generator().manual_seed(0)
    x, dq = torch.randn(R, 32, 4, generator=g), torch.randn(R, 32, 3, generator=g)
    p = hand.views(flat)
    q_hand, hs = hand.forward_cached(p, x)
    grad_hand = hand.zeros()
    hand.backward(p, hs, dq, hand.views(grad_hand))
    _, grad_generic = generic.value_and_grad(flat, lambda n, x_, dq_: (n(x_) * dq_).sum(), x, dq)
    torch.testing.assert_close(q_hand, generic.apply(flat, x), rtol=1e-6, atol=1e-6)
    torch.testing.assert_close(grad_hand, grad_generic, rtol=1e-6, atol=1e-6)
    assert not torch.equal(grad_hand, torch.zeros_like(grad_hand))


def test_the_hand_path_is_chosen_for_exactly_the_plain_relu_mlp():
    class MyMLP(MLP):
        pass

    assert stack_module(MLP(4, 2, [8], "relu"), num_runs=2).hand
    assert stack_module(QNetwork(4, 2, [8], dueling=True), num_runs=2).hand
    assert not stack_module(MLP(4, 2, [8], "relu"), num_runs=2, backprop="autograd").hand
    assert not stack_module(MLP(4, 2, [8], "tanh"), num_runs=2).hand
    assert not stack_module(MyMLP(4, 2, [8], "relu"), num_runs=2).hand  # a subclass may change forward


def test_build_network_fills_sizes_and_names_the_key_on_errors():
    net = build_network({"_target_": "rl_lab.agents.networks.MLP", "hidden": [8], "activation": "tanh"},
                        n_inputs=3, n_outputs=2)
    assert isinstance(net.act, nn.Tanh) and net.trunk[0].in_features == 3 and net.head.out_features == 2
    for spec, match in (({"_target_": "no_such_package.Net"}, "agent.network: no_such_package.Net"),
                        ({"_target_": "torch.nn.Linear"}, "unexpected keyword argument 'n_inputs'"),
                        ({"_target_": "rl_lab.agents.networks.MLP", "activation": "swish"}, "unknown activation"),
                        ({"_target_": "numpy.zeros"}, "agent.network"),
                        ({"hidden": [8]}, "agent.network needs a _target_")):
        with pytest.raises(ConfigError, match=match) as info:
            build_network(spec, n_inputs=3, n_outputs=2)
        assert "\n" not in str(info.value)


# ------------------------------------------------------------------ stacked_forward (no vmap)
class TanhMLPByVmap(MLP):
    """The tanh MLP with a forward of its own and no stacked_forward of its own: has_stacked_forward
    must refuse it (it would otherwise run MLP's), so it goes through vmap."""

    def forward(self, x):
        return super().forward(x)


def test_stacked_forward_is_used_for_exactly_the_classes_that_define_it():
    from rl_lab.kit.actor_critic import ActorCritic
    from rl_lab.batched.stacked import has_stacked_forward

    assert has_stacked_forward(MLP(4, 2, hidden=[8]))
    assert not has_stacked_forward(TanhMLPByVmap(4, 2, hidden=[8]))  # its forward is not MLP's
    assert not has_stacked_forward(QNetwork(4, 2, hidden=[8], dueling=True))  # QNetwork changes forward
    assert not has_stacked_forward(SmallConv())
    assert has_stacked_forward(ActorCritic(MLP(4, 2, hidden=[8]), SmallConv()))  # mixes both per child


def test_the_batched_path_equals_vmap_per_run_for_losses_and_gradients():
    """batched_value_and_grad through MLP.stacked_forward (bmm) against the same network run
    through vmap (a subclass without stacked_forward), and against value_and_grad (vmap of
    grad), on one loss written once for both shapes."""
    fast_template = MLP(4, 3, hidden=[16, 8], activation="tanh")
    slow_template = TanhMLPByVmap(4, 3, hidden=[16, 8], activation="tanh")
    fast = StackedModule(module=fast_template, num_runs=R)
    slow = StackedModule(module=slow_template, num_runs=R)
    flat = fast.init_flat(rngs([0, 1, 2]))
    g = torch.Generator().manual_seed(3)
    x, y = torch.randn(R, 12, 4, generator=g), torch.randn(R, 12, 3, generator=g)

    def loss(net, x_, y_):  # reduces over the batch axes only: (R, B, 3) -> (R,), (B, 3) -> ()
        return (torch.tanh(net(x_)) - y_).square().sum(-1).mean(-1)

    loss_fast, grad_fast, _ = fast.batched_value_and_grad(flat, loss, x, y)
    loss_slow, grad_slow, _ = slow.batched_value_and_grad(flat, loss, x, y)
    loss_vmap, grad_vmap = fast.value_and_grad(flat, loss, x, y)
    for want_loss, want_grad in ((loss_slow, grad_slow), (loss_vmap, grad_vmap)):
        np.testing.assert_allclose(loss_fast.numpy(), want_loss.numpy(), rtol=1e-6)
        np.testing.assert_allclose(grad_fast.numpy(), want_grad.numpy(), rtol=1e-5, atol=1e-7)
    with torch.no_grad():
        out = fast.run_forward(fast.views(flat), x)
    for k in range(R):  # and each run is the plain module with its weights
        np.testing.assert_allclose(out[k].numpy(), fast.run_module(flat, k)(x[k]).detach().numpy(), rtol=1e-5, atol=1e-6)


# ------------------------------------------------------------------ narrow heads
@pytest.mark.parametrize("outputs", [1, 2])
def test_narrow_head_backward_matches_autograd_of_baddbmm(outputs):
    """MLP.stacked_forward's head of 1 or 2 outputs backpropagates through NarrowLinear, whose dW
    is computed the other way round: the forward is baddbmm's bit for bit, dX and db are equal
    to autograd's of baddbmm, and dW is equal up to the kernel's summation order (on the
    machine of benchmarks/bench_floor.py it is equal bit for bit too)."""
    from rl_lab.batched.heads import stacked_head

    g = torch.Generator().manual_seed(outputs)
    x, w, b = torch.randn(4, 256, 64, generator=g), torch.randn(4, 64, outputs, generator=g), torch.randn(4, outputs, generator=g)
    dz = torch.randn(4, 256, outputs, generator=g)
    leaves = [t.clone().requires_grad_() for t in (x, w, b)]
    out = stacked_head(*leaves)
    assert out.grad_fn is not None and type(out.grad_fn).__name__ == "NarrowLinearBackward"
    ours = torch.autograd.grad(out, leaves, dz)
    ref_leaves = [t.clone().requires_grad_() for t in (x, w, b)]
    ref_out = torch.baddbmm(ref_leaves[2].unsqueeze(1), ref_leaves[0], ref_leaves[1])
    ref = torch.autograd.grad(ref_out, ref_leaves, dz)
    assert torch.equal(out, ref_out)
    assert torch.equal(ours[0], ref[0]) and torch.equal(ours[2], ref[2])  # dX, db
    torch.testing.assert_close(ours[1], ref[1], rtol=1e-5, atol=1e-5)  # dW
    with torch.no_grad():  # acting: plain baddbmm, the same numbers
        assert torch.equal(stacked_head(x, w, b), ref_out)
