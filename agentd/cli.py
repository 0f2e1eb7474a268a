"""The `agentd` command line: a table of subcommands, each implemented beside the code it
drives (the module named in :data:`MODULES` registers its parsers with ``add_parsers``).

User mistakes (a bad mission file, a bad flag value) end with one clear line on stderr and
exit status 2, never a traceback; see :func:`main` for the other exit statuses.
"""

from __future__ import annotations

import argparse
import importlib
import os
import sys

from agentd.errors import UsageError

__all__ = ["GROUPS", "MODULES", "build_parser", "main"]

#: the modules that register subcommands, each with ``add_parsers(sub)``
MODULES = (
    "agentd.runtime.cli",  # run
    "agentd.tools.cli_fleet",  # launch, router, certs, cmd
    "agentd.tools.cli_recordings",  # record, recover, replay, export, view
    "agentd.tools.cli_bench",  # bench, bench-qp, bench-link, bench-wire, fault-matrix
    "sim.batch.cli",  # sim, bench-plant, retime, scenarios
    "sim.emulators.cli",  # emulate
)

#: how `agentd --help` lists the subcommands: (group, what it is for, its commands)
GROUPS: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    ("fly", "fly a fleet", ("run", "launch")),
    ("simulate", "simulate missions and vehicles", ("sim", "scenarios", "retime", "emulate")),
    ("analyse", "look at flights and measure", ("replay", "export", "recover", "bench", "bench-qp", "bench-link",
                                                "bench-wire", "bench-plant", "fault-matrix")),
    ("operate", "watch and steer a flying fleet", ("cmd", "record", "view")),
    ("deploy", "put a fleet on machines", ("certs", "router")),
)


class _GroupedHelp(argparse.RawDescriptionHelpFormatter):
    """Lists the subcommands under the headings of :data:`GROUPS` instead of one block."""

    def _format_action(self, action: argparse.Action) -> str:
        if not isinstance(action, argparse._SubParsersAction):
            return super()._format_action(action)
        helps = {a.dest: a.help or "" for a in action._choices_actions}
        width = max(len(n) for n in helps) + 2
        out = []
        for group, what, names in GROUPS:
            out.append(f"  {group}: {what}\n")
            out += [f"    {n:<{width}}{helps[n]}\n" for n in names if n in helps]
        return "".join(out)


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="agentd", description="Distributed MPC formation control for quadrotor fleets.",
                                formatter_class=_GroupedHelp)
    sub = p.add_subparsers(dest="command", required=True, metavar="COMMAND", title="commands")
    for name in MODULES:
        importlib.import_module(name).add_parsers(sub)
    grouped = [n for _g, _w, names in GROUPS for n in names]
    registered = list(sub.choices)
    if sorted(grouped) != sorted(registered):  # a programming error: every command in exactly one group
        raise RuntimeError(f"agentd.cli.GROUPS lists {sorted(grouped)}, the modules register {sorted(registered)}")
    return p


def _user_errors() -> tuple[type[Exception], ...]:
    """The error types that mean a user mistake: one line, exit status 2."""
    from agentd.config.machine import MachineError
    from agentd.config.mission import MissionError
    from agentd.control.errors import ControlError
    from agentd.runtime.recorder import RecordingError
    from agentd.tools.cmd import OffsetsError

    return (MissionError, MachineError, UsageError, ControlError, OffsetsError, RecordingError)


def main(argv: list[str] | None = None) -> int:
    """Exit status: 0 done; 1 a failed check or a vehicle that did not start (look before
    retrying); 2 a user mistake; 3 a launch that timed out; 4 the bus could not be reached
    (safe to retry); 130 interrupted."""
    from agentd.bus.transport import TransportError, apply_tls_flags
    from drivers.base import DriverError

    args = build_parser().parse_args(argv)
    try:
        try:
            apply_tls_flags(args)
        except ValueError as e:
            raise UsageError(str(e)) from None
        return args.func(args)
    except _user_errors() as e:
        print(f"agentd {args.command}: error: {e}", file=sys.stderr)
        return 2
    except DriverError as e:  # nothing has flown: the vehicle did not start (or refused): look before retrying
        print(f"agentd {args.command}: error: {e}", file=sys.stderr)
        return 1
    except TransportError as e:  # nothing has flown: the bus could not be reached (safe to retry)
        print(f"agentd {args.command}: error: {e}", file=sys.stderr)
        return 4
    except BrokenPipeError:  # `agentd ... | head`: not an error of ours
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except OSError as e:  # an output path that cannot be written, a full disk
        print(f"agentd {args.command}: error: {e.filename or ''}: {e.strerror or e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"agentd {args.command}: interrupted", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
