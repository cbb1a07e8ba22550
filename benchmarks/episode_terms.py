"""What a trained policy's return is made of: for each checkpoint, its final evaluation replayed
(the same episode seeds, deterministic actions, the saved normalization statistics), with each
episode's length and the sum of every reward term the MuJoCo environment reports (the
`reward_*` entries of its info: forward progress, control cost, the bonus for staying alive).

A return alone does not say whether a policy walks, stands still or falls. Ant-v4 pays 1 for
every step its torso stays in the healthy height range and charges 0.5 |a|^2 for control, so an
ant that stands still with small actions for 1000 steps scores near 1000 without moving.

The return column equals the run's recorded final evaluation (`final_eval_mean` in its record)
when the checkpoint is the run's last. One exception: TRPO checkpoints from before commit
"TRPO: the line search writes each step into the parameters in place". Until then the line search
left the policy's weights as views of one vector, a reloaded agent had them in fresh memory, and
the matrix products could differ in the last bit. A continuous head's action carries that bit into
the simulator, and on Humanoid it grows into another episode (TRPO Humanoid-v4 gaussian seed 1 of
the trpo-humanoid group: 2884.0 recorded, 2444.2 replayed; the same weights put back into one
vector give 2884.0 again).

For a discrete head each episode also gets `action_std`: the standard deviation of the action the
policy samples (in [-1, 1] units, exact from its bin probabilities), per dimension, averaged over
the dimensions and the episode's states; the printed line averages it over every state of the
replay. It measures how wide the head stays, in the units of a gaussian's std (a floor for
`--min-std` is chosen from it).

With --sampled the same episodes are played with actions drawn from the policy, as in training.
The training return (`episodic_return` in a record) is that stochastic policy's; the evaluations
are of its mean or modal bin, and the two can differ by more than the seeds do.

Each replay is also written as a small record to commit, benchmarks/records/replays/<run>.json
(<run>__sampled.json with --sampled; <run> is the checkpoint's folder): the command that reruns it
and each episode's return, length and reward terms. Checkpoints are not committed, so a number
quoted from a replay can be checked there after its checkpoint is gone.

Usage:
    python benchmarks/episode_terms.py benchmarks/runs/ppo__Ant-v4__*/checkpoint.pt [--sampled]
"""

import json
import sys
from collections import defaultdict
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import torch
import tyro

ROOT = Path(__file__).resolve().parent.parent
REPLAYS = ROOT / "benchmarks" / "records" / "replays"  # results.py reads only the files of records/ itself
sys.path.insert(0, str(ROOT))
import acktr_unimodal  # noqa: E402
import ppo_unimodal  # noqa: E402
import trpo_unimodal  # noqa: E402

SCRIPTS = {script.ALGORITHM: script for script in (ppo_unimodal, trpo_unimodal, acktr_unimodal)}


@dataclass
class Args:
    checkpoints: tyro.conf.Positional[list[str]]
    """checkpoint.pt files written by any of the three training scripts"""
    episodes: int = 10
    """episodes per checkpoint (the training scripts' final evaluation has 10)"""
    sampled: bool = False
    """sample each action from the policy, as the training rollouts do, instead of taking the
    deterministic one (the evaluations' mean or modal bin); seeded per episode"""


def episode_terms(path: str, episodes: int, sampled: bool = False) -> tuple[str, list[dict[str, float]]]:
    """A label for the checkpoint and, per episode, its return, length and summed reward terms."""
    try:  # our own pickled file: load only checkpoints you trust
        checkpoint = torch.load(path, map_location="cpu", weights_only=False)
        script = SCRIPTS[checkpoint["algorithm"]]
    except Exception:  # noqa: BLE001 - a missing, unreadable or foreign file gets the same line
        raise SystemExit(f"error: cannot read {path!r} as a checkpoint of a training script") from None
    saved = script.Args(**checkpoint["args"])
    env = script.make_env(saved.env_id)
    agent = script.Agent(env.observation_space.shape[0], env.action_space.shape[0], saved)
    normalizer = script.Normalizer(env.observation_space.shape[0], saved.num_envs, saved.gamma)
    script.restore(checkpoint, agent, normalizer)
    rows = []
    for episode in range(episodes):  # the episodes of the scripts' evaluate(), term by term
        (obs, _), done, row = env.reset(seed=saved.seed + 10_000 + episode), False, defaultdict(float)
        torch.manual_seed(saved.seed + 10_000 + episode)
        while not done:
            obs_tensor = torch.as_tensor(normalizer.observation(obs[None], update=False))
            with torch.no_grad():
                dist = agent.distribution(obs_tensor)
                sample = dist.sample() if sampled else agent.head.deterministic(dist)
                action = agent.head.to_unit_action(sample)[0].numpy()
            if isinstance(agent.head, script.DiscreteHead):
                probs, values = dist.base_dist.probs[0], agent.head.bin_values
                variance = (probs * values**2).sum(-1) - (probs * values).sum(-1) ** 2
                row["action_std"] += float(variance.clamp(min=0).sqrt().mean())
            obs, reward, terminated, truncated, info = env.step(action)
            row["return"] += float(reward)
            row["length"] += 1
            for term, value in info.items():
                if term.startswith("reward_"):
                    row[term.removeprefix("reward_")] += float(value)
            done = terminated or truncated
        if "action_std" in row:
            row["action_std"] /= row["length"]  # a mean over the states, where the other terms are sums
        rows.append(dict(row))
    label = f"{checkpoint['algorithm']} {saved.env_id} {saved.policy} s{saved.seed} at {checkpoint['global_step']}"
    label += " (sampled actions)" if sampled else ""
    return label, rows


def write_replay(path: str, episodes: int, sampled: bool, label: str, rows: list[dict[str, float]]) -> Path:
    """One checkpoint's replay as a record (REPLAYS): the command that reruns it, its label and rows."""
    checkpoint = Path(path).resolve()
    shown = checkpoint.relative_to(ROOT) if checkpoint.is_relative_to(ROOT) else checkpoint
    command = f"python benchmarks/episode_terms.py {shown} --episodes {episodes}" + (" --sampled" if sampled else "")
    replay = REPLAYS / f"{checkpoint.parent.name}{'__sampled' if sampled else ''}.json"
    replay.parent.mkdir(parents=True, exist_ok=True)
    replay.write_text(json.dumps({"command": command, "label": label, "episodes": rows}, indent=1))
    return replay


def main(args: Args) -> None:
    for path in args.checkpoints:
        label, rows = episode_terms(path, args.episodes, args.sampled)
        means = {term: np.mean([row[term] for row in rows]) for term in rows[0]}
        if "action_std" in means:  # over every state of the replay, not per episode: the floor's definition
            means["action_std"] = np.average(
                [row["action_std"] for row in rows], weights=[row["length"] for row in rows]
            )
        print(f"{label}: " + ", ".join(f"{term} {value:.{3 if term == 'action_std' else 1}f}" for term, value in means.items())
              + f" (mean of {len(rows)} episodes; shortest {min(row['length'] for row in rows):.0f})")  # fmt: skip
        print(f"  wrote {write_replay(path, args.episodes, args.sampled, label, rows)}")


if __name__ == "__main__":
    torch.set_num_threads(1)
    main(tyro.cli(Args))
