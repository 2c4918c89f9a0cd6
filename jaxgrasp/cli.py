"""The `jaxgrasp` command: hand, evaluate, synth, plan, sweep.

Bad input ends with one line on stderr (`jaxgrasp: error: ...`) and exit code 2, never a
traceback. SIGINT / SIGTERM end long commands cleanly: outputs are written atomically, so a
file is either complete or absent, and the command says what it saved.
"""

from __future__ import annotations

import argparse
import math
import signal
import sys

from jaxgrasp.errors import JaxgraspError


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit code 2
        self.exit(2, f"{self.prog}: error: {message}\n")


class Interrupted(Exception):
    """Raised by the SIGINT / SIGTERM handler so long commands can stop cleanly."""


def _floats(n: int | None = None):
    def parse(text: str) -> list[float]:
        try:
            values = [float(v) for v in text.split(",")]
        except ValueError:
            raise argparse.ArgumentTypeError(
                f"expected comma-separated numbers, got {text!r}"
            ) from None
        if n is not None and len(values) != n:
            raise argparse.ArgumentTypeError(f"expected {n} numbers, got {len(values)}: {text!r}")
        if not all(math.isfinite(v) for v in values):
            raise argparse.ArgumentTypeError(f"expected finite numbers, got {text!r}")
        return values

    return parse


def _add_hand(p):
    p.add_argument("--model", "--hand", dest="model", default="lms",
                   help="lms, allegro, or a path to an MJCF file (default: lms)")


def _add_object(p):
    p.add_argument("--object", default="cylinder",
                   help="cylinder, box, sphere, capsule, ellipsoid, cup, or a mesh path")
    p.add_argument("--radius", type=float, help="radius (m)")
    p.add_argument("--height", type=float, help="full height (m)")
    p.add_argument("--size", type=_floats(3), help="box full sizes x,y,z (m)")
    p.add_argument("--mass", type=float, help="mass (kg)")
    p.add_argument("--mu", type=float, help="friction coefficient")
    p.add_argument("--pose", type=_floats(7), help="x,y,z,qw,qx,qy,qz in the hand frame")
    p.add_argument("--edge-margin", type=float,
                   help="forbid contacts within this distance (m) of a sharp edge (default: "
                        "0.001 on a box or a mesh, none on the other shapes; 0: none)")
    p.add_argument("--fingers", help="the fingers at P1,P2,P3 (names), e.g. thumb,index,middle")


def _add_problem(p):
    p.add_argument("--weights", default="cylinder",
                   help="cylinder, parallelepiped, or A1,A2,A3 (default: cylinder)")


def build_parser() -> argparse.ArgumentParser:
    parser = _Parser(prog="jaxgrasp", description=__doc__.splitlines()[0])
    sub = parser.add_subparsers(dest="command", required=True, parser_class=_Parser)

    p = sub.add_parser("hand", help="summary of a hand model")
    _add_hand(p)
    p.add_argument("--json", action="store_true", help="print JSON")

    p = sub.add_parser("evaluate", help="evaluate one chromosome")
    _add_hand(p)
    _add_object(p)
    _add_problem(p)
    p.add_argument("--chromosome", type=_floats(7), required=True,
                   help="X,Y,Z,phi1,phi2,phi3,alpha (object frame, radians)")
    p.add_argument("--json", action="store_true", help="print the grasp record as JSON")

    p = sub.add_parser("synth", help="synthesise an optimal grasp with the paper's GA")
    _add_hand(p)
    _add_object(p)
    _add_problem(p)
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--pop", type=int, help="population size (paper: 24)")
    p.add_argument("--generations", type=int, help="maximum generations (paper: 1000)")
    p.add_argument("--json", action="store_true", help="print the grasp record as JSON")
    p.add_argument("--out", help="also write the record to this JSON file")

    p = sub.add_parser("plan", help="plan a manipulation task with regrasps")
    _add_hand(p)
    _add_object(p)
    _add_problem(p)
    p.add_argument("--task", choices=["rotate", "translate"], default="rotate")
    p.add_argument("--axis", type=_floats(3), default=[0.0, 0.0, 1.0])
    p.add_argument("--point", type=_floats(3), help="a point on the axis (default: the object)")
    p.add_argument("--angle", type=float, default=180.0, help="total rotation (degrees)")
    p.add_argument("--direction", type=_floats(3), default=[0.0, 0.0, 1.0])
    p.add_argument("--distance", type=float, default=0.03, help="total translation (m)")
    p.add_argument("--step", type=float, help="step: degrees (rotate) or metres (translate)")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--lookahead", action=argparse.BooleanOptionalAction, default=True,
                   help="prefer grasps that can continue the task furthest (beyond the paper; "
                        "default on)")
    p.add_argument("--max-retreats", type=int,
                   help="when no regrasp is found at a limit, go back along the track and try "
                        "again up to this many times (default: PlannerConfig's, 6)")
    p.add_argument("--attempts", type=int,
                   help="plans made from the start, each with another key, while they stop "
                        "short (default: PlannerConfig's, 2)")
    p.add_argument("--reassign", action=argparse.BooleanOptionalAction, default=None,
                   help="when every attempt stops short, plan once more with each other finger "
                        "assignment, the thumb at P1 (default: on, off with --fingers)")
    p.add_argument("--out", default="out", help="output folder (plan.json, plan.png, plan.gif)")
    p.add_argument("--no-figures", action="store_true", help="write plan.json only")
    p.add_argument("--json", action="store_true", help="print the summary as JSON")

    p = sub.add_parser("sweep", help="run a parameter sweep from a JSON config (resumable)")
    p.add_argument("config", help="sweep configuration (JSON)")
    p.add_argument("--out", help="output folder (default: from the config)")
    return parser


def _handle_signal(signum, frame):
    raise Interrupted(signal.Signals(signum).name)


def _configure_jax() -> None:
    """A persistent compilation cache (~/.cache/jaxgrasp/xla, or $JAXGRASP_CACHE; empty: none).

    Compiling the evaluator, the GA and the planner's scans takes minutes on a small CPU; the
    cache makes a second run of the same command start at once. A cache directory the caller
    already configured is kept.
    """
    import os
    from pathlib import Path

    import jax

    cache = os.environ.get("JAXGRASP_CACHE", str(Path.home() / ".cache" / "jaxgrasp" / "xla"))
    if not cache or jax.config.jax_compilation_cache_dir:
        return
    jax.config.update("jax_compilation_cache_dir", cache)
    jax.config.update("jax_persistent_cache_min_compile_time_secs", 2.0)


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    _configure_jax()
    signal.signal(signal.SIGTERM, _handle_signal)
    signal.signal(signal.SIGINT, _handle_signal)
    from jaxgrasp import commands

    try:
        return getattr(commands, args.command)(args) or 0
    except JaxgraspError as e:
        print(f"jaxgrasp: error: {e}", file=sys.stderr)
        return 2
    except Interrupted as e:
        print(f"jaxgrasp: interrupted by {e}; {commands.saved_message()}", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
