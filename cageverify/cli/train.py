"""`cageverify train`, `train-a2c`, `plot-training`, `plot-reward` and `results`: training
the policies, and the figures and test of what was trained."""

import json
import sys
from pathlib import Path
from typing import Annotated

import typer

from cageverify.cli.common import (
    EvidenceOpt,
    ensure_output_dir,
    exit_bad_input,
    lock_output_dir,
    note,
    progress_bar,
    write_evidence,
)
from cageverify.errors import InputError
from cageverify.io import load_json


def train(
    ctx: typer.Context,
    config: Annotated[Path, typer.Argument(help="Training config TOML (training/*.toml).")],
    seed: Annotated[int | None, typer.Option(help="Override the config's seed.")] = None,
    out_dir: Annotated[Path | None, typer.Option("--out", "-o", help="Run folder (default runs/<env>__<name>__<seed>__<time>).")] = None,
    resume: Annotated[bool, typer.Option("--resume", help="Continue from the run folder's last checkpoint.")] = False,
    episodes: Annotated[int | None, typer.Option(help="Override the episode budget.", min=1)] = None,
    episode_steps: Annotated[int | None, typer.Option(help="Override the episode length (steps).", min=1)] = None,
    json_out: Annotated[bool, typer.Option("--json", help="Print the result as JSON.")] = False,
    evidence: EvidenceOpt = None,
) -> None:
    """Train a DDPG policy with the safety cage as weak supervision (the paper's method)."""
    import time

    from cageverify import spec as specmod
    from cageverify.train import config as cfgmod
    from cageverify.train.trainer import main as train_main

    try:
        cfg = cfgmod.load(config, seed=seed, episodes=episodes, episode_steps=episode_steps)
        specmod.resolve(cfg.spec)
    except InputError as e:
        exit_bad_input(e)
    ensure_output_dir(evidence, "--evidence")
    if out_dir is None:
        if resume:
            exit_bad_input(InputError(None, "--out", "--resume needs the run folder to continue"))
        out_dir = Path("runs") / f"VehicleFollowing__{cfg.name}__{cfg.seed}__{int(time.time())}"
    lock_output_dir(ctx, out_dir, "--out")
    with progress_bar(f"training {cfg.name}", total=cfg.episodes, quiet=json_out) as progress:
        try:
            result = train_main(cfg, out_dir, resume=resume, progress=progress)
        except InputError as e:  # e.g. a checkpoint that is not a weights-only one
            exit_bad_input(e)
    doc = {"out": str(result.out_dir), "episodes": result.episodes, "env_steps": result.env_steps,
           "updates": result.updates, "collisions": result.collisions, "wall_s": round(result.wall_s, 2)}
    if evidence:
        from cageverify import records

        write_evidence(records.train, evidence, result.out_dir, config, command=sys.argv)
    if json_out:
        print(json.dumps(doc, indent=2))
    else:
        note(f"trained {cfg.name} (seed {cfg.seed}): {result.episodes} episodes, {result.env_steps:,} env steps, "
             f"{result.updates:,} updates, {result.collisions} collisions, {result.wall_s:.1f} s -> "
             f"{result.out_dir}/policy")


def train_a2c(
    config: Annotated[Path, typer.Argument(help="A2C follower config (TOML), e.g. training/a2c.toml.")],
    seed: Annotated[int, typer.Option(help="Run seed.")] = 0,
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="Run folder (policy/, metrics.jsonl, config.json).")]
    = Path("runs/a2c"),
) -> None:
    """Train the A2C vehicle follower (the paper's earlier baseline) with the adversary's A2C code."""
    from cageverify.train import a2c

    ensure_output_dir(out_dir, "--out")
    try:
        cfg = a2c.load_config(config)
        with progress_bar("training") as progress:
            path = a2c.train_follower(cfg, out_dir, seed=seed, progress=progress)
    except InputError as e:
        exit_bad_input(e)
    note(f"wrote {path}")


def plot_training(
    runs: Annotated[list[Path], typer.Argument(help="Run folders (with metrics.jsonl); seeds of a model are averaged.")],
    output: Annotated[Path, typer.Option("-o", "--output", help="Image file (png, pdf or svg).")] = Path("training.png"),
    window: Annotated[int, typer.Option(help="Moving-average window [episodes].", min=1)] = 20,
) -> None:
    """Per-episode training reward, raw and moving average (the paper's Figures 5 and 6)."""
    from cageverify.train.plots import plot_training as draw
    from cageverify.train.plots import read_metrics

    groups: dict[str, list[Path]] = {}
    for r in runs:
        if not r.is_dir():
            exit_bad_input(InputError(r, None, "not a training run folder (expected a folder with config.json and "
                                      "metrics.jsonl)"))
        try:
            cfg = load_json(r / "config.json", max_bytes=2**20)
            if not isinstance(cfg, dict):
                raise InputError(r / "config.json", None, f"expected a JSON object, got {type(cfg).__name__}")
            if not read_metrics(r):
                raise InputError(r / "metrics.jsonl", None, "no episodes logged: nothing to plot")
        except InputError as e:
            exit_bad_input(e)
        except (OSError, ValueError) as e:
            exit_bad_input(InputError(r, None, f"not a training run folder ({e})"))
        groups.setdefault(str(cfg.get("name", r.name)), []).append(r)
    ensure_output_dir(output.parent, "--output")
    draw(groups, output, window=window)
    note(f"wrote {output}")


def plot_reward(
    output: Annotated[Path, typer.Option("-o", "--output", help="Image file (png, pdf or svg).")] = Path("reward.png"),
) -> None:
    """Draw the training reward as a function of the headway."""
    from cageverify.train.plots import plot_reward as draw

    ensure_output_dir(output.parent, "--output")
    draw(output)
    note(f"wrote {output}")


def results(
    runs_root: Annotated[Path, typer.Argument(help="Folder of runs: <model>/seed<k>/ (e.g. training/runs).")],
    out_dir: Annotated[Path, typer.Option("--out", "-o", help="Where the curves and results.json go.")] = Path("training"),
    test_episodes: Annotated[int, typer.Option(help="Naturalistic test episodes per seed (5 min each).", min=1)] = 24,
) -> None:
    """Training figures and a naturalistic test (cages disabled) of every trained model."""
    from cageverify.train.results import build

    if not runs_root.is_dir():
        exit_bad_input(InputError(runs_root, None, "not a folder"))
    ensure_output_dir(out_dir, "--out")
    try:
        res, table = build(runs_root, out_dir, test_episodes)
    except InputError as e:
        exit_bad_input(e)
    if not res:
        exit_bad_input(InputError(runs_root, None, "no finished runs (<model>/seed<k>/policy) found"))
    print(table)
