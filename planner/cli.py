"""``press plan``: plan a profile and write its report, plots, image and summary."""

from __future__ import annotations

import argparse
import sys
from pathlib import Path

from core.cliargs import existing_file, from_node
from core.config import CRANK_SPEED_RPM, DEFAULT_MACHINE, DEFAULT_PROFILE
from core.schema import ConfigError

from .errors import RevisionError


def register(sub) -> None:
    p = sub.add_parser(
        "plan",
        help="plan a motion profile offline and write the firmware table image",
        description="Trajectory planning and optimisation (paper §2-3): spline, inverse kinematics, "
        "criterion box, revision, torque estimate, table image.",
    )
    p.add_argument("--profile", dest="profile_option", type=existing_file, default=None, metavar="YAML",
                   help=f"motion profile (default: {DEFAULT_PROFILE})")
    p.add_argument("profile", nargs="?", type=existing_file, default=None, metavar="PROFILE",
                   help="the profile given positionally, as before --profile (accepted alias)")
    p.add_argument("--machine", type=existing_file, default=str(DEFAULT_MACHINE),
                   help="machine YAML (default: %(default)s)")
    p.add_argument("--out", default="out/plan", help="output directory (default: %(default)s)")
    p.add_argument("--no-plots", action="store_true", help="skip the PNG plots")
    p.add_argument("--rpm", type=from_node(CRANK_SPEED_RPM), default=None,
                   help="crank speed to plan for, r/min (default: the profile's crank_speed_rpm)")
    p.set_defaults(func=run)


def image_path(out: Path, profile_name: str) -> Path:
    return out / f"{profile_name}.img"


def run(args: argparse.Namespace) -> int:
    # the planner pulls in scipy (about 2 s): imported here, not by every `press` process
    from .plan import infeasible_message, plan_files
    from .report import text_report, write_plots, write_summary

    option = getattr(args, "profile_option", None)     # --profile; the positional is the old spelling
    if args.profile and option and args.profile != option:
        raise ConfigError("--profile", "", f"two profiles given ({option} and positional "
                                           f"{args.profile}): give one")
    args.profile = option or args.profile or str(DEFAULT_PROFILE)
    out = Path(args.out)
    if args.rpm is not None and not 1.0 <= args.rpm <= 120.0:
        raise ConfigError("--rpm", "", f"{args.rpm:g} is out of range (allowed 1 .. 120 r/min)")
    try:
        p = plan_files(args.machine, args.profile, rpm=args.rpm)
    except RevisionError as exc:
        print(f"press plan: {args.profile}: {exc}", file=sys.stderr)
        return 1
    if not p.feasible:
        # every check printed, the image not written: the firmware must never get it
        print(text_report(p))
        out.mkdir(parents=True, exist_ok=True)
        plots = [] if args.no_plots else write_plots(p, out)
        write_summary(p, out / "summary.json", {"image": None, "plots": [str(x) for x in plots],
                                                  "profile_file": str(args.profile),
                                                  "machine_file": str(args.machine)})
        print(f"press plan: {args.profile}: {infeasible_message(p)}", file=sys.stderr)
        return 1
    out.mkdir(parents=True, exist_ok=True)
    img = p.image(args.profile, args.machine)
    ipath = image_path(out, p.profile.name)
    img.write(ipath)
    plots = [] if args.no_plots else write_plots(p, out)
    write_summary(p, out / "summary.json", {"image": str(ipath), "plots": [str(x) for x in plots],
                                              "profile_file": str(args.profile), "machine_file": str(args.machine)})
    print(text_report(p))
    print(f"wrote {ipath} ({len(img.to_bytes())} bytes), {out / 'summary.json'}"
          + (f", {len(plots)} plots" if plots else ""))
    return 0
