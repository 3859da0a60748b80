"""agent.compile for PPO: each minibatch's step (gather, loss, backward, clip, target-KL veto, Adam)
as one torch.compile graph (rl_lab/batched/graph_step.py GraphGradientStep).

Between the compiled and the eager path one update agrees within a float tolerance (fused loops
sum in another order); on the compiled path a seed repeats itself, resumes and splits between
processes bit for bit."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from rl_lab.config import ConfigError
from rl_lab.experiment import build
from rl_lab.runner import Runner
from tests.conftest import RecordedCheckpoints, make_cfg

pytestmark = pytest.mark.usefixtures("one_torch_thread")  # tests/conftest.py

# clip_range_vf and target_kl together once broke Inductor's fusion (rl_lab/batched/graph_step.py);
# a target KL this small stops runs' updates after a step or a few, each at its own
SMALL = ["agent=ppo", "agent.n_steps=16", "agent.batch_size=16", "agent.n_epochs=3", "runner.envs_per_run=2",
         "runner.episodes=null", "agent.ent_coef=0.01", "agent.clip_range_vf=0.3", "agent.target_kl=1e-5"]
STATE = ("params", "exp_avg", "exp_avg_sq", "adam_steps")
# float32 parameters of order 1 after one update of a few Adam steps of size <= lr = 3e-4: the eager
# and compiled sums differ in their last bits, so their parameters within a few float32 ulps
ATOL, RTOL = 1e-6, 1e-5


def built(*overrides, runs=3, steps=32, compile=True):
    cfg = make_cfg(*SMALL, f"runner.runs={runs}", f"runner.steps={steps}", f"agent.compile={str(compile).lower()}",
                   *overrides)
    return build(cfg)


def trained(*overrides, runs=3, steps=32, compile=True, callbacks=(), state=None):
    b = built(*overrides, runs=runs, steps=steps, compile=compile)
    runner = Runner(env=b.env, agent=b.agent, schedule=b.schedule, episodes=None, steps=steps, seeds=b.seeds,
                    env_seeds=b.env_seeds, callbacks=callbacks)
    if state is not None:
        runner.restore(state)
    return b.agent, runner.run()


@pytest.mark.slow  # a cold compile of the graph (20-60 s of one worker) would take a tenth of make test: make e2e
def test_one_compiled_update_equals_the_eager_one_within_float_tolerance():
    """One rollout of 16 vector steps, then one update (3 epochs of 2 minibatches) on each path:
    the same rollout, the same target-KL stops, parameters and moments within float tolerance."""
    eager, res_e = trained("agent.workers=1", compile=False)
    compiled, res_c = trained("agent.workers=1")
    assert compiled.learner.graph is not None and eager.learner.graph is None
    assert eager.updates == compiled.updates == 1
    np.testing.assert_array_equal(res_c.returns_RE, res_e.returns_RE)  # the rollout came before any update
    # runs stopped on the target KL, each after its own number of steps: the veto ran in the graph
    assert eager.kl_stops_R.sum() >= 1 and compiled.kl_stops_R.tolist() == eager.kl_stops_R.tolist()
    assert compiled.adam_steps.tolist() == eager.adam_steps.tolist() and len(set(eager.adam_steps.tolist())) > 1
    assert not torch.equal(compiled.params, built("agent.workers=1", compile=False).agent.params)  # it learned
    torch.testing.assert_close(compiled.params, eager.params, atol=ATOL, rtol=RTOL)
    torch.testing.assert_close(compiled.exp_avg, eager.exp_avg, atol=1e-9, rtol=1e-4)
    torch.testing.assert_close(compiled.exp_avg_sq, eager.exp_avg_sq, atol=1e-12, rtol=1e-4)


@pytest.mark.slow  # a second graph compiled cold: make e2e
def test_a_gaussian_policys_compiled_update_equals_the_eager_one_within_float_tolerance():
    """PPO over a Box (Pendulum-v1): the diagonal Gaussian's log-probabilities and entropy in the graph."""
    box = ("env=gym", "env.id=Pendulum-v1", "agent.target_kl=null", "agent.workers=1")
    eager, res_e = trained(*box, compile=False)
    compiled, res_c = trained(*box)
    assert compiled.continuous and eager.updates == compiled.updates == 1
    np.testing.assert_array_equal(res_c.returns_RE, res_e.returns_RE)
    assert compiled.adam_steps.tolist() == eager.adam_steps.tolist() == [6.0] * 3  # 3 epochs x 2 minibatches
    assert not torch.equal(compiled.params, built(*box, compile=False).agent.params)
    torch.testing.assert_close(compiled.params, eager.params, atol=ATOL, rtol=RTOL)
    torch.testing.assert_close(compiled.exp_avg_sq, eager.exp_avg_sq, atol=1e-12, rtol=1e-4)


@pytest.mark.slow  # graphs for 2-run, 3-run and 4-run shares compiled (a minute cold): make e2e
def test_the_compiled_path_repeats_splits_and_is_batch_invariant_bit_for_bit():
    """On the compiled path: the same seed twice, one process or two (the helper's share of one run
    computed as a pair), and runs 0-1 of a 4-run batch against a 2-run batch, all bit for bit."""
    one, res_one = trained("agent.workers=1", steps=200)
    again, res_again = trained("agent.workers=1", steps=200)
    two, res_two = trained("agent.workers=2", steps=200)
    assert two.shared_step.pool is not None and len(two.shared_step.pool.procs) == 1
    for other, res in ((again, res_again), (two, res_two)):
        np.testing.assert_array_equal(res.returns_RE, res_one.returns_RE)
        for name in STATE:
            assert torch.equal(getattr(other, name), getattr(one, name)), name
        np.testing.assert_array_equal(other.kl_stops_R, one.kl_stops_R)
    two.close()
    four, res_four = trained("agent.workers=1", "agent.target_kl=null", runs=4, steps=200)
    pair, res_pair = trained("agent.workers=1", "agent.target_kl=null", runs=2, steps=200)
    n = res_pair.episodes_R
    for k in range(2):
        np.testing.assert_array_equal(res_four.returns_RE[k, : n[k]], res_pair.returns_RE[k, : n[k]])
    assert torch.equal(four.params[:2], pair.params)


@pytest.mark.slow  # a graph compiled for each of the three processes' shapes: make e2e
def test_the_compiled_path_resumes_mid_rollout_bit_for_bit(tmp_path):
    ref, reference = trained("agent.workers=1", runs=2, steps=200)
    checkpoints = RecordedCheckpoints(tmp_path, every=5)
    trained("agent.workers=1", runs=2, steps=200, callbacks=[checkpoints])
    state = checkpoints.saved[0]
    assert state["agent"]["updates"] >= 1 and state["agent"]["rollout_pos"] != 0  # inside a later rollout
    again, result = trained("agent.workers=1", runs=2, steps=200, state=state)
    np.testing.assert_array_equal(result.returns_RE, reference.returns_RE)
    for name in STATE:
        assert torch.equal(getattr(again, name), getattr(ref, name)), name


def test_agent_compile_for_ppo_on_a_gpu_is_refused_by_key():
    with pytest.raises(ConfigError, match=r"agent\.compile: compiles the update for agent\.device=cpu only"):
        make_cfg("agent=ppo", "agent.compile=true", "agent.device=cuda")
