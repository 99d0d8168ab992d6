"""navdemo: the whole registration workflow on the simulated Vicra, end to end.

Starts vicra-sim, tracker-server and registration-service as separate processes with the commands
docker-compose.yml declares (rewritten for one host: free ports, 127.0.0.1), drives the workflow through
regctl, prints the error table next to the true target error, writes the session directory under --out,
stops every process and exits 0 only when the registration succeeded.
"""

from __future__ import annotations

import argparse
import json
import logging
import signal
import sys
import time
from pathlib import Path
from types import FrameType

from navdemo.compose import COMPOSE_FILE, ComposeError, load_compose
from navdemo.processes import ServiceStartError
from navdemo.regctl import RegctlError
from navdemo.simcontrol import SimControlError
from navdemo.workflow import (
    SERVICE_ORDER,
    Demo,
    DemoFailure,
    DemoOptions,
    DemoResult,
    InputError,
    format_table,
)
from protocols import package_version

logger = logging.getLogger(__name__)

EXIT_OK, EXIT_FAILED, EXIT_USAGE, EXIT_SERVICE = 0, 1, 2, 3


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(
        prog="navdemo",
        description=__doc__,
        formatter_class=argparse.RawDescriptionHelpFormatter,
        epilog="Exit codes: 0 registration succeeded (status ok and true TRE under --max-tre-mm), "
        "1 registration failed or a workflow step failed, 2 bad usage, 3 a service did not start.",
    )
    parser.add_argument(
        "--model", type=Path, help="bone model (STL, PLY, OBJ, VTK, VTP); default the bundled femur"
    )
    parser.add_argument(
        "--landmarks",
        type=Path,
        help="planned landmarks (.mrk.json, .fcsv, .csv); default: a farthest-point set on the exposed bone",
    )
    parser.add_argument(
        "--surface-points", type=int, default=10, metavar="N", help="surface points (default 10)"
    )
    parser.add_argument(
        "--seed", type=int, default=1, help="seed for the simulator and the touched points (default 1)"
    )
    parser.add_argument("--out", type=Path, help="output folder (default ./demo-output/<UTC timestamp>)")
    parser.add_argument(
        "--landmark-count", type=int, default=4, metavar="N", help="landmarks to plan (default 4)"
    )
    parser.add_argument(
        "--landmark-error-mm",
        type=float,
        default=1.5,
        help="RMS distance between a planned landmark and where it is touched (default 1.5)",
    )
    parser.add_argument(
        "--max-tre-mm",
        type=float,
        default=1.0,
        help="success needs the true TRE RMS below this (default 1.0)",
    )
    parser.add_argument(
        "--guided",
        action="store_true",
        help="touch the points the service suggests (SuggestPoint, with a realistic miss), then run the same case "
        "unguided and print both side by side",
    )
    parser.add_argument(
        "--exposure-radius-mm",
        type=float,
        default=40.0,
        help="--guided: the exposed bone, within this of the first landmark (default 40)",
    )
    parser.add_argument(
        "--miss-mm",
        type=float,
        default=2.5,
        help="--guided: RMS distance along the bone between a suggested and the touched point (default 2.5)",
    )
    parser.add_argument(
        "--hands-free-landmarks",
        action="store_true",
        help="collect the landmarks hands-free: StartLandmarkDetection, then the simulated stylus pivots on each "
        "landmark and the service collects it",
    )
    parser.add_argument(
        "--standard-ports",
        action="store_true",
        help="use the cart's ports (18944, 18945, 8765, 8766) instead of free ephemeral ones",
    )
    parser.add_argument(
        "--keep-running",
        action="store_true",
        help="after the run keep the services up (e.g. for 3D Slicer) until Ctrl-C",
    )
    parser.add_argument(
        "--compose-file", type=Path, default=COMPOSE_FILE, help="default: the project's docker-compose.yml"
    )
    parser.add_argument(
        "--print-commands", action="store_true", help="print the service commands as JSON and exit"
    )
    parser.add_argument("-v", "--verbose", action="count", default=0, help="more log output (-vv for debug)")
    parser.add_argument("--version", action="version", version=f"%(prog)s {package_version()}")
    return parser


def _validate(parser: argparse.ArgumentParser, args: argparse.Namespace) -> None:
    for name in ("model", "landmarks"):
        path = getattr(args, name)
        if path is not None:
            if not path.is_file():
                parser.error(f"--{name}: {path} is not a file")
            setattr(args, name, path.resolve())
    if args.surface_points < 3:
        parser.error("--surface-points must be at least 3")
    if args.landmark_count < 3:
        parser.error("--landmark-count must be at least 3")
    if not 0 <= args.landmark_error_mm <= 20:
        parser.error("--landmark-error-mm must be between 0 and 20")
    if not args.max_tre_mm > 0:
        parser.error("--max-tre-mm must be positive")
    if not 5 <= args.exposure_radius_mm <= 500:
        parser.error("--exposure-radius-mm must be between 5 and 500")
    if not 0 <= args.miss_mm <= 20:
        parser.error("--miss-mm must be between 0 and 20")


class _Terminated(Exception):
    pass


def _on_sigterm(signum: int, frame: FrameType | None) -> None:
    raise _Terminated()


def main(argv: list[str] | None = None) -> int:
    parser = build_parser()
    args = parser.parse_args(argv)
    _validate(parser, args)
    level = logging.WARNING - 10 * min(args.verbose, 2)
    logging.basicConfig(level=level, format="%(asctime)s %(levelname)s %(name)s: %(message)s")

    try:
        project = load_compose(args.compose_file)
        missing = [s for s in SERVICE_ORDER if s not in project.services]
        if missing:
            raise ComposeError(f"{args.compose_file}: missing services {missing}")
    except ComposeError as exc:
        print(f"navdemo: {exc}", file=sys.stderr)
        return EXIT_USAGE

    out = args.out or Path("demo-output") / time.strftime("%Y%m%dT%H%M%SZ", time.gmtime())
    options = DemoOptions(
        model=args.model,
        landmarks=args.landmarks,
        surface_points=args.surface_points,
        seed=args.seed,
        out=out.resolve(),
        landmark_count=args.landmark_count,
        landmark_error_mm=args.landmark_error_mm,
        max_tre_mm=args.max_tre_mm,
        standard_ports=args.standard_ports,
        keep_running=args.keep_running,
        guided=args.guided,
        exposure_radius_mm=args.exposure_radius_mm,
        miss_mm=args.miss_mm,
        hands_free_landmarks=args.hands_free_landmarks,
    )
    bin_dir = Path(sys.executable).parent
    demo = Demo(project, options, bin_dir=bin_dir, say=lambda text: print(text, flush=True))
    if args.print_commands:
        print(json.dumps(demo.commands, indent=2))
        return EXIT_OK

    demo.say(f"navdemo {package_version()}: output in {options.out}")
    try:
        demo.prepare_inputs()  # before anything is written or started
    except InputError as exc:
        print(f"navdemo: {exc}", file=sys.stderr)
        return EXIT_USAGE
    options.out.mkdir(parents=True, exist_ok=True)
    signal.signal(signal.SIGTERM, _on_sigterm)
    result: DemoResult | None = None
    try:
        demo.start_services()
        result = demo.run_workflow()
        print(format_table(result))
        if result.comparison:
            print(result.comparison)
        if result.session_dir is not None:
            print(f"Session directory: {result.session_dir}")
        (options.out / "navdemo.json").write_text(
            json.dumps(
                {
                    "succeeded": result.succeeded,
                    "problems": result.problems,
                    "true_tre_mm": result.true_tre_mm,
                    "targets": result.targets,
                    "status": result.report.get("status"),
                    "session_dir": str(result.session_dir) if result.session_dir else None,
                    "elapsed_s": result.elapsed_s,
                    "commands": demo.commands,
                },
                indent=2,
            )
            + "\n",
            encoding="utf-8",
        )
        if options.keep_running:
            net = demo.network
            print(
                f"Services keep running: tracker-server 127.0.0.1:{net.local_port('tracker-server', 18944)} and "
                f"registration-service 127.0.0.1:{net.local_port('registration-service', 18945)} (OpenIGTLink), "
                f"vicra-sim control 127.0.0.1:{net.local_port('vicra-sim', 8766)}. Ctrl-C stops them.",
                flush=True,
            )
            print(f"Workflow panel: {demo.panel_url}", flush=True)
            print(
                "Open it in a browser (or in 3D Slicer's NavregPanel module) and press Reset to run the "
                "registration yourself: the simulated hand rests the stylus on the next landmark to collect, "
                "then on a new point of the bone every few seconds.",
                flush=True,
            )
            demo.keep_running()
        if result.succeeded:
            print(f"navdemo: registration succeeded in {result.elapsed_s:.1f} s")
            return EXIT_OK
        print("navdemo: registration FAILED: " + "; ".join(result.problems))
        return EXIT_FAILED
    except ServiceStartError as exc:
        print(f"navdemo: {exc}", file=sys.stderr)
        return EXIT_SERVICE
    except (DemoFailure, RegctlError, SimControlError, OSError, ValueError) as exc:
        print(f"navdemo: {exc}", file=sys.stderr)
        return EXIT_FAILED
    except (KeyboardInterrupt, _Terminated):
        print("navdemo: interrupted; stopping the services", file=sys.stderr)
        return 130
    finally:
        # a second Ctrl-C or SIGTERM must not interrupt the clean-up
        signal.signal(signal.SIGINT, signal.SIG_IGN)
        signal.signal(signal.SIGTERM, signal.SIG_IGN)
        demo.stop_services()
        if result is not None:
            try:
                demo.record_ground_truth(result)
            except (OSError, ValueError) as exc:
                print(f"navdemo: could not add the ground truth to the report: {exc}", file=sys.stderr)
        # The handlers stay ignoring: navdemo ends here, and a second signal arriving just after the clean-up would
        # otherwise kill it (exit -2) instead of letting it return its code.
        print(
            f"navdemo: logs in {options.out / 'logs'}", file=sys.stderr
        ) if not args.print_commands else None


if __name__ == "__main__":
    sys.exit(main())
