"""``mecanum-jax inspect``: what a recording holds, like ``ros2 bag info``."""

from __future__ import annotations

from ._common import UserError, add_log_options, examples, log_spec, significant

HELP = "what a recording holds (like ros2 bag info)"
DESCRIPTION = """\
List a recording's topics (type, message count, span, mean rate, longest gap), the
mecanum_jax metadata it carries (vehicle parameters, truth, run description), and the
problems `fit` would meet reading it (missing roles, topics of the wrong type, with the
--topic or --wheel that would fix them).  Reads MCAP, rosbag2 sqlite3 (.db3) and ROS 1
(.bag) recordings, files or rosbag2 folders."""
EPILOG = examples(
    "mecanum-jax inspect datasets/nexus_run.mcap",
    "mecanum-jax inspect my_bag/ --vehicle robot.toml      # read it as the vehicle file says",
    "mecanum-jax inspect run.mcap --json > run-info.json",
)


def add_parser(subparsers):
    p = subparsers.add_parser("inspect", help=HELP, description=DESCRIPTION, epilog=EPILOG)
    p.add_argument("log", help=".mcap, .db3 or .bag file, or rosbag2 folder")
    p.add_argument(
        "--json",
        action="store_true",
        help="print the same as JSON (full-precision values, for scripts)",
    )
    p.add_argument(
        "--vehicle",
        metavar="TOML",
        help="vehicle file whose [topics], [wheels] and log keys say how to read the log "
        "(default: none; the log's own names)",
    )
    add_log_options(p)
    p.set_defaults(handler=run)
    return p


def run(args) -> int:
    import mecanum_jax as mj

    try:
        info = mj.describe_log(args.log, spec=log_spec(args))
    except mj.LogError as exc:
        raise UserError(str(exc)) from None
    except OSError as exc:
        raise UserError(f"{args.log}: {exc.strerror or exc}") from None
    if args.json:
        import json

        print(json.dumps(info, indent=2))
        return 0
    print(format_info(info))
    return 0


def format_info(info: dict) -> str:
    """The text :func:`mecanum_jax.describe_log`'s ``info`` is printed as; metadata
    numbers to 6 significant digits (the JSON keeps them whole)."""
    topics = info["topics"]
    lines = [f"Files:     {', '.join(info['files'])}"]
    starts = [t["start_s"] for t in topics.values() if t["start_s"] is not None]
    ends = [t["start_s"] + t["duration_s"] for t in topics.values() if t["start_s"] is not None]
    if starts:
        lines.append(f"Duration:  {max(ends) - min(starts):.3f} s")
    lines.append(f"Messages:  {sum(t['count'] for t in topics.values())}")
    lines.append("Topics:")
    width = max([len(k) for k in topics] + [5])
    for name, t in topics.items():
        rate = f"{t['rate_hz']:8.2f} Hz" if t["rate_hz"] else "       - Hz"
        gap = f"max gap {t['max_gap_s'] * 1e3:8.2f} ms" if t["max_gap_s"] is not None else ""
        lines.append(
            f"  {name:<{width}}  {t['type']:<32} {t['count']:7d} msgs  {t['duration_s']:8.3f} s  {rate}  {gap}".rstrip()
        )
    for name in ("mecanum_jax.vehicle", "mecanum_jax.truth", "mecanum_jax.run"):
        if name in info["metadata"]:
            items = ", ".join(f"{k} = {significant(v)}" for k, v in info["metadata"][name].items())
            lines.append(f"{name}: {items}")
    if info["problems"]:
        lines.append("Problems:")
        lines.extend(f"  - {p}" for p in info["problems"])
    else:
        lines.append("Problems:  none found")
    return "\n".join(lines)
