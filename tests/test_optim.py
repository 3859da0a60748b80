"""The kit's per-run optimizers (rl_lab/kit/optim.py) against torch.optim, one optimizer per run."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rl_lab.kit.optim import SGD, Adam, RMSprop

R, P = 3, 7


def stepped_beside_torch(make, make_torch, lr, steps=20):
    """Steps the kit optimizer over R rows and R torch optimizers side by side on the same
    gradients; run 1 skips some steps and must keep its parameters and state then."""
    g = torch.Generator().manual_seed(1)
    params = torch.randn(R, P, generator=g)
    opt = make(params)
    refs = [torch.nn.Parameter(params[k].clone()) for k in range(R)]
    torch_opts = [make_torch([p]) for p in refs]
    for t in range(steps):
        opt.grads.copy_(torch.randn(R, P, generator=g))
        step = np.array([True, t % 3 != 0, True])
        opt.step(step, lr)
        for k in np.flatnonzero(step):
            refs[k].grad = opt.grads[k].clone()
            torch_opts[k].step()
    return params, refs, opt


@pytest.mark.parametrize("name", ["rmsprop", "sgd", "adam"])
def test_each_run_steps_as_its_own_torch_optimizer(name):
    kinds = {
        "rmsprop": (lambda p: RMSprop(p, lr=7e-4, alpha=0.99, eps=1e-5),
                    lambda ps: torch.optim.RMSprop(ps, lr=7e-4, alpha=0.99, eps=1e-5, foreach=False)),
        "sgd": (lambda p: SGD(p, lr=0.05), lambda ps: torch.optim.SGD(ps, lr=0.05, foreach=False)),
        "adam": (lambda p: Adam(p, lr=1e-3), lambda ps: torch.optim.Adam(ps, lr=1e-3, foreach=False)),
    }
    params, refs, opt = stepped_beside_torch(*kinds[name], lr=None)
    for k in range(R):
        np.testing.assert_array_equal(params[k].numpy(), refs[k].detach().numpy(), err_msg=f"run {k}")
    assert opt.steps.tolist() == [20, 13, 20]  # run 1 skipped t = 0, 3, ..., 18


def test_a_scheduled_step_size_follows_each_runs_own_updates():
    """lr over unit updates: a run's step t (0-based) uses the schedule at its own t, so a run
    that skipped steps is behind in its decay; checked against SGD by hand."""
    lr = {"name": "linear", "start": 0.1, "end": 0.0, "horizon": 4, "unit": "updates"}
    params = torch.zeros(2, 1)
    opt = SGD(params, lr=lr)
    for t in range(6):
        opt.grads.fill_(-1.0)  # every step adds its step size
        opt.step(np.array([True, t % 2 == 0]))
    # run 0: t = 0..5 -> 0.1, 0.075, 0.05, 0.025, 0, 0; run 1: its t = 0, 1, 2 -> 0.1, 0.075, 0.05
    np.testing.assert_allclose(params[:, 0].numpy(), [0.25, 0.225], rtol=1e-6)


def test_a_schedule_over_env_steps_reads_the_clock():
    env_steps = np.array([0, 50])
    opt = SGD(torch.zeros(2, 1), lr={"name": "linear", "start": 0.1, "end": 0.0, "horizon": 100, "unit": "steps"},
              clock=lambda: env_steps)
    np.testing.assert_allclose(opt.step_size(), [0.1, 0.05])


@pytest.mark.parametrize("make", [lambda p: Adam(p, lr=1e-2), lambda p: RMSprop(p, lr=1e-2), lambda p: SGD(p, lr=1e-2)])
def test_a_range_of_runs_steps_those_runs_only_and_as_the_whole_stack_would(make):
    """A process's share of the runs (agent.workers): the runs [lo, hi) step exactly as in a
    step of all runs; the others are untouched."""
    g = torch.Generator().manual_seed(3)
    start, grads = torch.randn(4, P, generator=g), torch.randn(4, P, generator=g)
    whole, ranged = make(start.clone()), make(start.clone())
    for opt in (whole, ranged):
        opt.grads.copy_(grads)
    whole.step(np.ones(4, bool))
    ranged.step(np.ones(4, bool), lo=1, hi=3)
    assert torch.equal(ranged.params[1:3], whole.params[1:3])
    assert torch.equal(ranged.params[[0, 3]], start[[0, 3]]) and ranged.steps.tolist() == [0, 1, 1, 0]
