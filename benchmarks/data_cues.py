"""The two data cues BatchIRL's ``"auto"`` settings read, on every dataset the benchmarks use.

For each bundled task x number of demonstrations x seed, and for ICU-Sepsis cohorts (5 and 25 actions), the data
are split as BatchIRL splits them (70/30 with the seed) and the cues of :mod:`sb3_batchirl.irl.data_cues` are read
as a run reads them: the ending AUC on the training split (the sign rule) and the action effect ratio of the
contrast's dynamics ensemble (fitted on the training split, read on the validation split; the discriminator's
basis). Prints one row per dataset and writes ``--out`` (JSON) with the decisions each cue makes.

    python -m benchmarks.data_cues --out benchmarks/results/data_cues.json
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path
from typing import Any

from benchmarks.methods import versions
from sb3_batchirl.data.buffer import DemonstrationBuffer
from sb3_batchirl.data.bundled import load_demonstrations
from sb3_batchirl.dynamics.ensemble import DynamicsEnsemble, fit_dynamics
from sb3_batchirl.irl import data_cues as cues
from sb3_batchirl.irl.contrast import ContrastSettings, capped
from sb3_batchirl.irl.reward_transform import auto_sign

OUT = Path("benchmarks/results/data_cues.json")


def read_cues(buffer: DemonstrationBuffer, seed: int) -> dict[str, Any]:
    """Both cues and the choices they make, for ``buffer`` as a default BatchIRL run with ``seed`` splits it."""
    began = time.perf_counter()
    train, val = buffer.split((0.7, 0.3), seed=seed)
    settings = ContrastSettings()
    model = fit_dynamics(capped(train, settings, seed), settings.n_members, seed, n_features=settings.dynamics_features)
    assert isinstance(model, DynamicsEnsemble)  # every dataset here has Box observations
    ratio = cues.action_effect_ratio(model, capped(val, settings, seed))
    return {
        "transitions": train.n_transitions,
        "ending_auc": cues.ending_auc(train),
        "sign": auto_sign(train),
        "sign_before": auto_sign(train, read_endings=False),
        "action_effect_ratio": ratio,
        "basis": settings.discriminator_basis(train.observation_space, lambda: ratio >= cues.STEER_RATIO),
        "basis_before": settings.discriminator_basis(train.observation_space),
        "seconds": time.perf_counter() - began,
    }


def datasets(seeds: list[int], sizes: list[int], icu_seeds: list[int]) -> list[tuple[str, int, int, Any]]:
    """``(task, size, seed, loader)`` of every dataset: the bundled tasks, then ICU-Sepsis cohorts."""
    rows: list[tuple[str, int, int, Any]] = []
    for env_id in ("CartPole-v1", "MountainCar-v0", "Acrobot-v1"):
        for n in sizes:
            for s in seeds:
                rows.append((env_id, n, s, lambda e=env_id, n=n, s=s: load_demonstrations(e).subsample(n, seed=s)))
    for control in ("vaso", "joint"):
        for s in icu_seeds:
            rows.append((f"ICU-Sepsis {control}", 10_000, s, lambda c=control, s=s: _cohort(c, s)))
    return rows


def _cohort(control: str, seed: int) -> DemonstrationBuffer:
    from benchmarks.sepsis_reward import cohort  # needs the icu-sepsis asset; imported only when asked for

    return cohort(10_000, seed, True, control)


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    """Entry point: read the cues on every dataset, print and write them."""
    parser = argparse.ArgumentParser(prog="python -m benchmarks.data_cues", description=__doc__)
    parser.add_argument("--seeds", type=int, nargs="+", default=[0, 1, 2, 3, 4])
    parser.add_argument("--n-demos", type=int, nargs="+", default=[10, 100])
    parser.add_argument("--icu-seeds", type=int, nargs="*", default=[0, 1, 2])
    parser.add_argument("--out", default=str(OUT))
    args = parser.parse_args(argv)
    rows = []
    for task, n, seed, load in datasets(args.seeds, args.n_demos, args.icu_seeds):
        row = {"task": task, "demos": n, "seed": seed, **read_cues(load(), seed)}
        rows.append(row)
        auc = "-" if row["ending_auc"] is None else f"{row['ending_auc']:.3f}"
        print(
            f"{task} {n} seed {seed}: ending AUC {auc} -> {row['sign']} (before {row['sign_before']}); "
            f"action effect ratio {row['action_effect_ratio']:.2f} -> {row['basis']} (before {row['basis_before']})",
            flush=True,
        )
    result = {
        "thresholds": {"goal_auc": cues.GOAL_AUC, "steer_ratio": cues.STEER_RATIO},
        "versions": versions(),
        "rows": rows,
    }
    Path(args.out).parent.mkdir(parents=True, exist_ok=True)
    Path(args.out).write_text(json.dumps(result, indent=1) + "\n")
    return rows


if __name__ == "__main__":
    main()
