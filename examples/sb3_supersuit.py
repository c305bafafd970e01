"""Train Stable-Baselines3 PPO on a tltl-bench environment through SuperSuit, the way a PettingZoo user would.

Run: ``.venv/bin/python examples/sb3_supersuit.py [--env nav2d-v0|cook_serve-v0] [--steps N] [--copies K]
[--episodes E]`` (the ``clients`` extra: ``pip install -e ".[clients]"``).

The environment is the PettingZoo front (`tltl_bench.envs.make`, one world, N = 1) with its FSPA reward
and CBF shield. SuperSuit turns each agent into one environment of an SB3 vector env
(``pettingzoo_env_to_vec_env_v1``) and stacks ``--copies`` of the world (``concat_vec_envs_v1``); one
policy then acts for every agent, so the agents need one observation and one action space: the kitchen's
two robots see 78 and 62 features, and ``pad_observations_v0`` pads the shorter with zeros (both act in
7 dimensions; ``pad_action_space_v0`` covers worlds where they do not). Afterwards the policy runs
``--episodes`` episodes in the PettingZoo front and prints, per agent, how many ended accepted by its
FSPA and how many in a violation.

The numbers this prints are an example's, not the benchmark's: the leaderboard's methods train on the
batched worlds (`tltl-bench run`).
"""

from __future__ import annotations

import argparse
import time


def make_vec_env(env_id: str, copies: int, **options):
    """The SB3 vector env of `env_id`'s PettingZoo front: each agent one sub-environment, `copies` worlds."""
    import supersuit as ss

    from tltl_bench.envs import make_parallel_env

    env = make_parallel_env(env_id, **options)
    if len({env.observation_space(a).shape for a in env.possible_agents}) > 1:
        env = ss.pad_observations_v0(env)
    if len({env.action_space(a).shape for a in env.possible_agents}) > 1:
        env = ss.pad_action_space_v0(env)
    venv = ss.pettingzoo_env_to_vec_env_v1(env)
    return ss.concat_vec_envs_v1(venv, copies, num_cpus=0, base_class="stable_baselines3"), env


def evaluate(model, env, episodes: int, seed: int = 1000) -> dict[str, dict[str, int]]:
    """Run `model` deterministically in the (padded) PettingZoo env; per agent, episodes accepted and violated."""
    out = {a: {"episodes": 0, "accepted": 0, "violations": 0} for a in env.possible_agents}
    for k in range(episodes):
        obs, _ = env.reset(seed=seed + k)
        last: dict[str, dict] = {}
        while env.agents:
            actions = {a: model.predict(obs[a], deterministic=True)[0] for a in env.agents}
            obs, _, _, _, infos = env.step(actions)
            last.update(infos)
        for a, info in last.items():
            out[a]["episodes"] += 1
            out[a]["accepted"] += int(bool(info.get("accepted")))
            out[a]["violations"] += int(bool(info.get("violation")))
    return out


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    parser.add_argument("--env", default="nav2d-v0", help="a registered id (tltl-bench envs)")
    parser.add_argument("--backend", default=None, help="the kitchen's backend (path or robosuite)")
    parser.add_argument("--steps", type=int, default=20_000, help="SB3 timesteps (agent steps, all copies)")
    parser.add_argument("--copies", type=int, default=4, help="worlds stacked into the vector env")
    parser.add_argument("--episodes", type=int, default=5, help="evaluation episodes afterwards")
    parser.add_argument("--seed", type=int, default=0)
    args = parser.parse_args(argv)
    from stable_baselines3 import PPO

    options = {} if args.backend is None else {"backend": args.backend}
    venv, env = make_vec_env(args.env, args.copies, **options)
    # SuperSuit's SB3 wrapper forwards VecEnv.seed, which its ConcatVecEnv lacks (SuperSuit 3.11, SB3
    # 2.9): seed the worlds through the inner env's reset instead; SB3's own reset then continues them.
    venv.venv.reset(seed=args.seed)
    model = PPO("MlpPolicy", venv, n_steps=256, batch_size=256, verbose=0)
    start = time.perf_counter()
    model.learn(args.steps, progress_bar=False)
    took = time.perf_counter() - start
    print(
        f"{args.env}: {args.steps:,} SB3 timesteps in {took:.1f} s ({args.steps / took:,.0f} agent steps/s)"
    )
    for agent, r in evaluate(model, env, args.episodes).items():
        print(
            f"  {agent}: accepted {r['accepted']}/{r['episodes']}, violations {r['violations']}/{r['episodes']}"
        )
    venv.close()


if __name__ == "__main__":
    main()
