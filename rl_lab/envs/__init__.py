"""Environments: the registry entries and Gymnasium ids rl-lab provides.

``cartpole`` and ``dpoac`` are rl-lab's own vector envs; ``gym`` is any registered
Gymnasium id through :mod:`rl_lab.envs.gym` (``env=gym env.id=Acrobot-v1``), batched
where rl-lab has a batched env for the id (CartPole-v1; Pendulum-v1,
:mod:`rl_lab.envs.pendulum`; Acrobot-v1, :mod:`rl_lab.envs.acrobot`; MountainCar-v0 and
MountainCarContinuous-v0, :mod:`rl_lab.envs.mountain_car`) unless ``env.vectorization=sync``.

An env entry point is a factory ``make_vector(config, num_envs, render_mode=None) -> VectorEnv``
returning a Gymnasium 1.x vector env with next-step autoreset and one RNG per
sub-env (``reset(seed=[...])`` seeds each), so run k depends only on its seed.
Optionally ``get_state() -> dict`` and ``set_state(dict)`` (arrays, numbers and
RNG states only) make its experiments checkpointable and resumable; an env
without them trains normally but takes no checkpoints (a warning says so).
"""

import gymnasium

from rl_lab.registry import envs

envs.register(
    "cartpole",
    "rl_lab.envs.cartpole:make_vector",
    description="Gymnasium CartPole-v1, per-run seeded vector env",
)
envs.register(
    "gym",
    "rl_lab.envs.gym:make_vector",
    description="any registered Gymnasium id: env=gym env.id=<id> (batched: CartPole-v1, Pendulum-v1, Acrobot-v1, "
                "MountainCar-v0, MountainCarContinuous-v0; else sync)",
)
envs.register(
    "dpoac",
    "rl_lab.envs.dpoac:make_vector",
    description="double inverted pendulum on a cart (Lagrangian model, RK4)",
)

if "rl_lab/DPOAC-v0" not in gymnasium.registry:
    gymnasium.register(
        "rl_lab/DPOAC-v0",
        entry_point="rl_lab.envs.dpoac:DPOACEnv",
        vector_entry_point="rl_lab.envs.dpoac:DPOACVectorEnv",
        max_episode_steps=None,  # the env truncates at its own max_steps
    )
