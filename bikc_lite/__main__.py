"""Command line: ``python -m bikc_lite <command> [options]``.

Each command lives in the module that implements it; that module exposes
``add_arguments(parser)`` and ``main(args) -> int``. Modules are imported only when
their command runs, so ``--help`` is fast and a broken optional dependency of one
command does not break the others.
"""

from __future__ import annotations

import argparse
import importlib
import sys

from .gl import RenderingUnavailable

# command -> (module, one-line help)
COMMANDS = {
    "toy": ("bikc_lite.toys", "train consistency (CT) and DDPM models on a 2-D toy and compare samplers"),
    "demos": ("bikc_lite.sim.demos", "record scripted ALOHA demonstrations as HDF5 episodes"),
    "keyposes": ("bikc_lite.keyposes_cli", "find per-arm and merged bimanual keyposes in demo episodes"),
    "train": ("bikc_lite.train", "train BiKC (keypose predictor + trajectory generator), CP or DP"),
    "eval": ("bikc_lite.eval_cli", "closed-loop evaluation of a trained policy in simulation"),
    "diagnose": ("bikc_lite.diagnose", "classify where closed-loop episodes fail (any seeds, demo seeds included)"),
    "pretrained": ("bikc_lite.pretrained_cli", "the policies shipped in data/pretrained: list, verify, reproduce, add"),
    "notebooks": ("bikc_lite.run_notebooks", "execute every notebook in order (the main job)"),
}


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="python -m bikc_lite", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", metavar="command")
    sub.required = True
    for name, (module, help_) in COMMANDS.items():
        p = sub.add_parser(name, help=help_, description=help_)
        p.set_defaults(_module=module)
    return parser


def main(argv: list[str] | None = None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = build_parser()
    # First pass: find the command, then let its module add its options.
    if argv and argv[0] in COMMANDS:
        try:
            module = importlib.import_module(COMMANDS[argv[0]][0])
        except RenderingUnavailable as exc:  # e.g. MUJOCO_GL names a backend that is not installed
            print(f"error: {exc}", file=sys.stderr)
            return 2
        sub = argparse.ArgumentParser(prog=f"python -m bikc_lite {argv[0]}",
                                      description=COMMANDS[argv[0]][1])
        module.add_arguments(sub)
        args = sub.parse_args(argv[1:])
        try:
            return int(module.main(args) or 0)
        except (ValueError, OSError, RenderingUnavailable) as exc:  # OSError: paths, permissions, a full disk
            print(f"error: {exc}", file=sys.stderr)
            return 2
        except KeyboardInterrupt:
            print("interrupted: files already complete were kept; nothing half-written is left under its name",
                  file=sys.stderr)
            return 130
    parser.parse_args(argv)  # prints usage / the list of valid commands and exits
    return 2


if __name__ == "__main__":
    sys.exit(main())
