"""Checkpoints (atomic, the last few kept), resuming a run, and the batch loop that saves
what it has when collection fails."""

from __future__ import annotations

import os
import sys
from dataclasses import MISSING, asdict, fields
from pathlib import Path

import torch
from omegaconf import DictConfig

from .config import ConfigError, ModelConfig, to_dict
from .run import Counters, Run


def save_checkpoint(run: Run, state: dict, counters: Counters) -> Path:
    """Write <run>/checkpoints/iter_<k>.pt atomically (tmp + rename), keep the last few."""
    folder = run.dir / "checkpoints"
    folder.mkdir(exist_ok=True)
    path = folder / f"iter_{counters.iterations:06d}.pt"
    payload = {
        **state,
        "counters": asdict(counters),
        "config": to_dict(run.cfg),
        "algo": run.cfg.algo.name,
        "torch_rng": torch.get_rng_state(),
        "format": 1,
    }
    tmp = path.with_suffix(".pt.tmp")
    torch.save(payload, tmp)
    os.replace(tmp, path)
    latest = folder / "latest"
    latest_tmp = folder / "latest.tmp"
    latest_tmp.write_text(path.name)
    os.replace(latest_tmp, latest)
    for old in sorted(folder.glob("iter_*.pt"))[: -run.cfg.keep_checkpoints]:
        old.unlink()
    run.saved_iteration = counters.iterations
    return path


def batches(collector, run: Run, counters: Counters, state):
    """The collector's batches. If collecting fails from outside the learner (a SUMO error
    in the learner's own env, workers that keep dying, Ctrl-C), the iterations done since the
    last checkpoint are saved first: the failure comes between iterations, so `state()` is
    whole, and `resume=<run>` goes on from there. Other errors (NaN actions from diverged
    weights, for instance) save nothing: the last periodic checkpoint stays `latest`."""
    from ..collectors import WorkerFault
    from ..envs import SimulationError

    if run.saved_iteration is None:
        run.saved_iteration = counters.iterations  # fresh: nothing to save; resumed: its checkpoint
    iterator = iter(collector)
    while True:
        try:
            batch = next(iterator)
        except StopIteration:
            return
        except (KeyboardInterrupt, WorkerFault, SimulationError) as exc:
            if run.saved_iteration != counters.iterations:
                try:
                    path = save_checkpoint(run, state(), counters)
                    print(
                        f"collection failed ({type(exc).__name__}); iterations up to {counters.iterations} "
                        f"are saved in {path}; go on with resume={run.dir}",
                        file=sys.stderr,
                        flush=True,
                    )
                except Exception as save_error:  # the collection error is the one to see
                    print(
                        f"collection failed ({type(exc).__name__}) and saving the iterations since the last "
                        f"checkpoint failed too: {save_error!r}",
                        file=sys.stderr,
                        flush=True,
                    )
            raise
        yield batch


def find_checkpoint(path) -> Path:
    """A checkpoint file, or a run folder / its checkpoints folder (-> the latest)."""
    p = Path(path)
    if p.is_dir():
        folder = p / "checkpoints" if (p / "checkpoints").is_dir() else p
        latest = folder / "latest"
        if latest.is_file() and (folder / latest.read_text().strip()).is_file():
            return folder / latest.read_text().strip()
        found = sorted(folder.glob("iter_*.pt"))
        if found:
            return found[-1]
        raise FileNotFoundError(f"no checkpoint in {p} (expected checkpoints/iter_*.pt)")
    if not p.is_file():
        raise FileNotFoundError(f"checkpoint {str(path)!r} does not exist; give a .pt file or a run folder")
    return p


def load_checkpoint(path) -> dict:
    """The contents of a checkpoint (a file, or a run folder: its latest), with its `path`
    added; a ValueError if the file is not a marl_drive checkpoint."""
    p = find_checkpoint(path)
    state = torch.load(p, map_location="cpu", weights_only=False)
    if not isinstance(state, dict) or state.get("format") != 1:
        raise ValueError(f"{p} is not a marl_drive checkpoint")
    state["path"] = str(p)
    return state


def check_resume_matches(cfg: DictConfig, state: dict) -> None:
    """A resumed run must build the same networks: same algorithm, agents, spaces, model."""
    saved = state["config"]
    current = to_dict(cfg)
    keys = [
        ("algo", "name"),
        ("env", "n_agents"),
        ("env", "action"),
        ("env", "observations"),
        ("model", None),
        ("scenario", "name"),
    ]
    for section, key in keys:
        a = saved[section] if key is None else saved[section][key]
        b = current[section] if key is None else current[section][key]
        if section == "model":  # keys added since the checkpoint was saved: it had their defaults
            defaults = {f.name: f.default for f in fields(ModelConfig) if f.default is not MISSING}
            a = {**{k: v for k, v in defaults.items() if k in b}, **a}
        if a != b:
            where = section if key is None else f"{section}.{key}"
            raise ConfigError(f"resume={state['path']}: the checkpoint has {where}={a!r}, this run {b!r}")


def restore(state: dict, counters: Counters, lr: float | None = None, **modules) -> None:
    """Load state dicts saved under the same names (loss, optim, buffer ...) and counters;
    `lr` (this run's learning rate) replaces the optimiser's saved one (the parts with a rate
    of their own take that)."""
    for name, module in modules.items():
        if module is not None:
            if isinstance(module, torch.nn.Module):
                load_module_state(module, state[name])
            else:
                module.load_state_dict(state[name])
    if lr is not None and "optim" in modules:  # every script's optimiser is an updates.Optimisers
        modules["optim"].set_lr(lr)
    for k, v in state["counters"].items():
        setattr(counters, k, v)
    torch.set_rng_state(state["torch_rng"])


CENTRALISED_HINT = (
    "A centralised critic (MAPPO, algo.centralised_critic=true) saved before the critics read which egos "
    "hold an observation has a narrower first layer: its actor still loads for evaluation and the zoo, "
    "but its training does not resume; train a new run"
)


def load_module_state(module: torch.nn.Module, saved: dict) -> None:
    """`load_state_dict`, also for buffers a module registers on first use (SACLoss's
    `_target_entropy`): a fresh module lacks them, so they are registered from the saved state.
    A tensor whose shape differs from this module's is a ValueError that names it."""
    current = module.state_dict()
    for key, value in saved.items():
        here = current.get(key)
        if isinstance(value, torch.Tensor) and isinstance(here, torch.Tensor) and value.shape != here.shape:
            hint = "resume with the same algorithm, model and loss terms"
            if ".head." in key and value.shape[:-1] == here.shape[:-1] and value.shape[-1] < here.shape[-1]:
                hint = CENTRALISED_HINT
            raise ValueError(
                f"the checkpoint's {key!r} has shape {tuple(value.shape)}, this run's {tuple(here.shape)}: {hint}"
            )
    missing, unexpected = module.load_state_dict(saved, strict=False)
    if missing:
        raise RuntimeError(f"the checkpoint lacks {missing} of {type(module).__name__}")
    for key in unexpected:
        owner, _, name = key.rpartition(".")
        target = module.get_submodule(owner)
        known = name in target._parameters or name in target._buffers or name in target._modules
        if known or not isinstance(saved[key], torch.Tensor):
            raise RuntimeError(f"the checkpoint has {key!r}, which {type(module).__name__} does not")
        if hasattr(target, name):  # the plain setting the buffer is computed from ("auto")
            delattr(target, name)
        target.register_buffer(name, saved[key].clone())


def start_or_resume(cfg: DictConfig, lr: float, **modules) -> Counters:
    """Fresh counters, or with `resume=PATH` the checkpoint's counters and the state of
    `modules` (loss, optim, buffer ...), after checking it builds the same networks."""
    counters = Counters()
    if cfg.resume:
        state = load_checkpoint(cfg.resume)
        check_resume_matches(cfg, state)
        restore(state, counters, lr=lr, **modules)
        print(
            f"resumed from {state['path']}: iteration {counters.iterations}, {counters.frames} frames",
            file=sys.stderr,
            flush=True,
        )
    return counters


def end_iteration(run: Run, cfg: DictConfig, counters: Counters, state) -> bool:
    """Checkpoint every `checkpoint_every` iterations and at the end (`state()` gives what to
    save), start an evaluation every `eval.every` iterations (in its own process); True once
    the frame budget is spent."""
    done = counters.frames >= cfg.collector.total_frames
    evaluate = cfg.eval.every > 0 and counters.iterations % cfg.eval.every == 0
    if counters.iterations % cfg.checkpoint_every == 0 or done or evaluate:
        path = save_checkpoint(run, state(), counters)
    if cfg.eval.every > 0:
        from ..eval.periodic import periodic_eval

        evaluator = periodic_eval(run, cfg)
        if evaluate:
            evaluator.start(path, counters)
        evaluator.poll(wait=done)  # logs a finished evaluation; at the end waits for the last one
    return done
