"""The `agentd run` command: one agent daemon from its machine file."""

from __future__ import annotations

import argparse
from pathlib import Path

from agentd.errors import UsageError, dump_json as _dump
from agentd.runtime.logs import setup_logging

__all__ = ["add_parsers"]


def cmd_run(args: argparse.Namespace) -> int:
    from agentd.runtime.daemon import run_daemon
    from agentd.config.machine import load_machine, machine_to_dict

    cfg = load_machine(args.config, agent_id=args.id, driver=args.driver, overrides=args.set or (),
                       mission_overrides=args.mission_set or ())
    if args.print_config:
        print(_dump(machine_to_dict(cfg)))
        return 0
    setup_logging(cfg.log.level, f"agentd[{cfg.agent_id}]", cfg.log.file)
    if args.ticks is not None and args.ticks < 1:
        raise UsageError("--ticks must be >= 1")
    summary = run_daemon(cfg, stats_path=str(args.stats) if args.stats else None, max_ticks=args.ticks)
    if args.stats is None:
        print(_dump(summary))
    return 0


def add_parsers(sub) -> None:
    """Register `run` on the sub-parsers of `agentd`."""
    r = sub.add_parser("run", help="run one agent daemon (one per quadrotor) from its machine file")
    r.add_argument("--config", required=True, type=Path, metavar="MACHINE.toml", help="the machine file (it includes the mission)")
    r.add_argument("--id", default=None, help="agent id (overrides agent.id of the machine file)")
    r.add_argument("--driver", default=None, help="driver name (overrides driver.name), e.g. kinematic")
    r.add_argument("--set", action="append", metavar="KEY=VALUE", help="override a machine key, e.g. daemon.start=now (repeatable)")
    r.add_argument("--mission-set", action="append", metavar="KEY=VALUE", help="override a key of the included mission (repeatable)")
    r.add_argument("--stats", type=Path, default=None, help="write the run's figures to this JSON file on exit (else print them)")
    r.add_argument("--ticks", type=int, default=None, help="stop after this many ticks (default: run until SIGTERM/SIGINT)")
    r.add_argument("--print-config", action="store_true", help="print the resolved configuration and exit")
    r.set_defaults(func=cmd_run)
