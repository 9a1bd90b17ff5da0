"""The `marl-drive` command line.

  marl-drive scenarios                     list the built-in scenarios
  marl-drive run [SCENARIO] [--agents N]   drive episodes with a baseline policy or zoo agent, print outcomes
                                           (--record DIR: write each episode; --view: watch them live)
  marl-drive view DIR_OR_FILE [--port P]   replay recorded episodes in the browser (a local web page)
  marl-drive demo [SCENARIO] [--out demo.gif]  drive one episode and write a GIF (camera on the egos)
  marl-drive train algo=ppo [key=value ...]  train (Hydra overrides; `marl-drive train --help`: every key)
  marl-drive eval checkpoint=PATH [episodes=N]  evaluate a checkpoint or a baseline (eval --help)
  marl-drive zoo list                      the social agent zoo
  marl-drive zoo add CHECKPOINT NAME       freeze a trained checkpoint as a zoo agent
  marl-drive study scaling [key=value ...]  the agent-count scaling study (report.md, PNGs; --help)
  marl-drive --version                     the installed version

train, eval and study take --config-dir DIR (or $MARL_DRIVE_CONFIG_DIR=DIR): presets of your
own as DIR/GROUP/NAME.yaml (GROUP: algo, scenario, model, logger) beside the built-in ones.
"""

from __future__ import annotations

import argparse
import json
import sys
import time


def _cmd_scenarios(args) -> int:
    from . import scenarios

    names = scenarios.names()
    width = max(len(n) for n in names)
    for name in names:
        print(f"{name:<{width}}  {scenarios.info(name).description}")
    return 0


def _episode(env, policy, seed, frames=None, frame_every: int = 1, pace: float = 0.0) -> tuple[int, float, dict]:
    """Drive one episode, at most one step per `pace` seconds of wall time (0: as fast as it
    goes); returns (steps, seconds, per-agent outcome)."""
    from .envs.core import EVENTS

    obs, infos = env.reset(seed=seed)
    returns = {a: 0.0 for a in env.possible_agents}
    outcome = {}
    steps, t0 = 0, time.perf_counter()
    while env.agents:
        if frames is not None and steps % frame_every == 0:
            frames.append(env.render())
        obs, rewards, terms, truncs, infos = env.step(policy(obs))
        steps += 1
        if pace:
            time.sleep(max(0.0, t0 + steps * pace - time.perf_counter()))
        for a, r in rewards.items():
            returns[a] += r
            if terms[a] or truncs[a]:
                ev = infos[a]["events"]
                outcome[a] = {
                    "outcome": next((e for e in EVENTS if ev[e]), "done"),
                    "return": round(returns[a], 2),
                    "route_progress_m": round(infos[a]["route_progress"], 1),
                }
    return steps, time.perf_counter() - t0, outcome


def _print_outcome(episode: int, steps: int, elapsed: float, outcome: dict) -> None:
    print(f"episode {episode}: {steps} steps in {elapsed:.2f} s ({steps / elapsed:.0f} steps/s)")
    for a in sorted(outcome, key=lambda name: int(name.rsplit("_", 1)[1])):
        o = outcome[a]
        print(f"  {a:>7}: {o['outcome']:<18} return {o['return']:>8.2f}  progress {o['route_progress_m']:>7.1f} m")


def _make(args, **extra):
    from . import make_env
    from .envs.config import DEFAULT_OBSERVATIONS

    return make_env(
        args.scenario,
        n_agents=args.agents,
        seed=args.seed,
        action=args.action,
        observations=DEFAULT_OBSERVATIONS,
        **extra,
    )


def _cmd_run(args) -> int:
    from .policies import make_policy

    if args.speed <= 0:
        raise ValueError(f"--speed {args.speed:g}: give a positive factor (1: real time)")
    env = _make(args, record=args.record, view=f"{args.host}:{args.port}" if args.view else None)
    results, pace = [], 0.0
    if args.view:
        pace = env.core.dt / args.speed
        print(f"live view at {env.core.live.url} (the episodes run at {args.speed:g}x real time)", flush=True)
    try:
        policy = make_policy(args.policy, env, seed=args.seed)
        for episode in range(args.episodes):
            steps, elapsed, outcome = _episode(
                env, policy, None if args.seed is None else args.seed + episode, pace=pace
            )
            _print_outcome(episode, steps, elapsed, outcome)
            results.append({"episode": episode, "steps": steps, "agents": outcome})
    finally:
        env.close()
    if args.json:
        with open(args.json, "w") as f:
            json.dump(results, f, indent=2)
    if args.record:
        print(
            f"recorded {len(env.core.recorder.written)} episode(s) in {args.record}; "
            f"replay them with: marl-drive view {args.record}"
        )
    return 0


def _cmd_view(args) -> int:
    from .replay.server import make_server

    try:
        server = make_server(args.path, host=args.host, port=args.port)
    except OSError as exc:
        if isinstance(exc, FileNotFoundError):
            raise
        raise ValueError(
            f"cannot listen on {args.host}:{args.port}: {exc.strerror or exc}; pick another --port (0: any free one)"
        ) from None
    print(f"marl-drive view: serving {args.path} at {server.url} (Ctrl-C to stop)", flush=True)
    if args.host not in ("127.0.0.1", "localhost", "::1"):
        print(
            f"marl-drive view: listening on {args.host}: anyone who can reach this machine can view the recordings",
            file=sys.stderr,
        )
    try:
        server.serve_forever()
    except KeyboardInterrupt:
        pass
    finally:
        server.server_close()
    return 0


def _cmd_demo(args) -> int:
    from .policies import make_policy
    from .replay import video
    from .replay.recorder import Capture

    if not args.out.lower().endswith((".gif", ".mp4")):
        raise ValueError(f"--out {args.out!r}: give a .gif or .mp4 file name")
    size = _size(args.size)
    env = _make(args)
    capture = Capture(env.core, limit=1)
    try:
        policy = make_policy(args.policy, env, seed=args.seed)
        steps, elapsed, outcome = _episode(env, policy, args.seed)
    finally:
        env.close()
    _print_outcome(0, steps, elapsed, outcome)
    rec = capture.recordings[0]
    frames = video.render(rec, size=size, every=args.frame_every)
    video.write(frames, args.out, fps=max(1.0, 1.0 / (rec.meta["dt"] * args.frame_every)))
    print(f"wrote {args.out} ({len(frames)} frames, {size[0]}x{size[1]}, the camera following the egos)")
    return 0


def version() -> str:
    """marl_drive's version (pyproject.toml reads it from here, so a wheel's metadata agrees)."""
    from . import __version__

    return __version__


def _size(text: str) -> tuple[int, int]:
    w, sep, h = text.lower().partition("x")
    if not (sep and w.isdigit() and h.isdigit() and int(w) >= 64 and int(h) >= 64):
        raise ValueError(f"--size {text!r}: give WIDTHxHEIGHT in pixels, each at least 64 (e.g. 640x360)")
    return int(w), int(h)


_FORWARDED = {
    "train": "marl_drive.train.cli:train",
    "eval": "marl_drive.train.cli:evaluate",
    "zoo": "marl_drive.zoo.cli:main",
    "study": "marl_drive.study:main",
}


def main(argv=None) -> int:
    from .envs.config import ACTION_TYPES
    from .policies import POLICIES

    argv = sys.argv[1:] if argv is None else list(argv)
    if argv and argv[0] == "--version":
        print(f"marl-drive {version()}")
        return 0
    if any(a == "--config-dir" or a.startswith("--config-dir=") for a in argv):
        from .train.config import ConfigError, take_config_dirs

        try:
            argv = take_config_dirs(argv)
        except ConfigError as exc:
            print(f"marl-drive: error: {exc}", file=sys.stderr)
            return 2
    if argv and argv[0] in _FORWARDED:  # key=value overrides go to the training entry points
        import importlib

        module, fn = _FORWARDED[argv[0]].split(":")
        return int(getattr(importlib.import_module(module), fn)(argv[1:]) or 0)
    parser = argparse.ArgumentParser(
        prog="marl-drive", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    parser.add_argument("--version", action="version", version=f"marl-drive {version()}")
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("scenarios", help="list the built-in scenarios").set_defaults(fn=_cmd_scenarios)
    sub.add_parser("train", help="train an algorithm: marl-drive train algo=ppo scenario=merge ...")
    sub.add_parser(
        "eval",
        help="evaluate a checkpoint or baseline: marl-drive eval checkpoint=PATH|policy=sumo episodes=N seeds=[0,1]",
    )
    sub.add_parser("zoo", help="the social agent zoo: marl-drive zoo list | add CHECKPOINT NAME")
    sub.add_parser("study", help="the scaling study: marl-drive study scaling n_agents=[1,2,4] frames=20000 ...")
    run = sub.add_parser("run", help="drive episodes with a baseline policy and print per-agent outcomes")
    demo = sub.add_parser("demo", help="drive one episode and write it as a GIF (or MP4)")
    for p in (run, demo):
        p.add_argument("scenario", nargs="?", default="loop", help="built-in name or a .net.xml/.sumocfg path")
        p.add_argument("--agents", type=int, default=4)
        p.add_argument("--action", choices=ACTION_TYPES, default="lane")
        p.add_argument(
            "--policy",
            default="random" if p is run else "keep_lane",
            help=f"{' or '.join(POLICIES)}, or any zoo agent name (marl-drive zoo list)",
        )
        p.add_argument("--seed", type=int, default=0)
    run.add_argument("--episodes", type=int, default=1)
    run.add_argument("--json", help="also write the outcomes to this JSON file")
    run.add_argument("--record", metavar="DIR", help="write every episode into DIR (replay: marl-drive view DIR)")
    run.add_argument(
        "--view", action="store_true", help="watch the episodes live in the browser (at --speed x real time)"
    )
    run.add_argument("--speed", type=float, default=1.0, help="with --view: simulated seconds per wall second")
    run.set_defaults(fn=_cmd_run)
    demo.add_argument("--out", default="demo.gif", help="output file, .gif or .mp4")
    demo.add_argument("--frame-every", type=int, default=2, help="keep every k-th step as a frame")
    demo.add_argument("--size", default="640x360", help="video size WIDTHxHEIGHT in pixels")
    demo.set_defaults(fn=_cmd_demo)
    view = sub.add_parser("view", help="replay recorded episodes in the browser: marl-drive view DIR_OR_FILE")
    view.add_argument("path", help="a recording (.npz) or a folder of them (record=DIR, run --record DIR)")
    for p in (run, view):
        p.add_argument("--port", type=int, default=8765, help="viewer port (0: any free one)")
        p.add_argument("--host", default="127.0.0.1", help="viewer address; the default serves this machine only")
    view.set_defaults(fn=_cmd_view)
    args = parser.parse_args(argv)
    try:
        return args.fn(args)
    except (ValueError, FileNotFoundError) as exc:
        print(f"marl-drive: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
