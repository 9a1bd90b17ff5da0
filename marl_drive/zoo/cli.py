"""`marl-drive zoo ...`: the social agent zoo from the shell.

marl-drive zoo list                          every agent: action types, observations, description
marl-drive zoo add CHECKPOINT NAME [--agent ego_i] [--description TEXT] [--force]
                                             freeze a trained checkpoint as the agent NAME
"""

from __future__ import annotations

import argparse
import sys


def _observations(spec) -> str:
    groups: dict[tuple, list[str]] = {}
    for action, kinds in spec.observations.items():
        groups.setdefault(kinds, []).append(action)
    if len(groups) == 1:
        return ", ".join(next(iter(groups))) or "-"
    return "; ".join(f"{'/'.join(actions)}: {', '.join(kinds) or '-'}" for kinds, actions in groups.items())


def _cmd_list(args) -> int:
    from . import info, names, zoo_dir

    rows = []
    for name in names():
        try:
            spec = info(name)
            rows.append((name, ", ".join(spec.actions), _observations(spec), spec.description, spec.source))
        except ValueError as exc:  # a broken plugin or file must not hide the others
            rows.append((name, "?", "?", f"cannot load: {exc}", "?"))
    width = max(len(r[0]) for r in rows)
    for name, actions, observations, description, source in rows:
        print(f"{name:<{width}}  actions: {actions}")
        print(f"{'':<{width}}  observations: {observations}")
        print(f"{'':<{width}}  {description}" + ("" if source == "built-in" else f"  [{source}]"))
    print(f"\n{len(rows)} agents; frozen agents live in {zoo_dir()} ($MARL_DRIVE_ZOO)")
    return 0


def _cmd_add(args) -> int:
    from .frozen import describe_inputs, freeze, load_payload

    path = freeze(args.checkpoint, args.name, agent=args.agent, description=args.description, force=args.force)
    payload = load_payload(path)
    src = payload["source"]
    print(
        f"added {args.name}: {payload['action']} actions from {src['algo']} ({src['frames']} frames"
        f"{', ' + src['agent'] if src['agent'] else ''}); reads {describe_inputs(payload)}"
    )
    print(f"written: {path}")
    return 0


def main(argv=None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    parser = argparse.ArgumentParser(
        prog="marl-drive zoo", description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter
    )
    sub = parser.add_subparsers(dest="command", required=True)
    sub.add_parser("list", help="list every zoo agent").set_defaults(fn=_cmd_list)
    add = sub.add_parser("add", help="freeze a trained checkpoint as a zoo agent")
    add.add_argument("checkpoint", help="a checkpoint .pt file or a run folder (its latest checkpoint)")
    add.add_argument("name", help="the agent's versioned name, e.g. merge_ppo-v0")
    add.add_argument("--agent", help="with one network per ego (model.share_params=false): whose, e.g. ego_0")
    add.add_argument("--description", help="one line for marl-drive zoo list")
    add.add_argument("--force", action="store_true", help="replace an existing file of that name")
    add.set_defaults(fn=_cmd_add)
    args = parser.parse_args(argv)
    try:
        return args.fn(args)
    except (ValueError, FileNotFoundError) as exc:
        print(f"marl-drive zoo: error: {exc}", file=sys.stderr)
        return 2


if __name__ == "__main__":
    sys.exit(main())
