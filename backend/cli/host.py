"""``exo host-check [--seconds S] [--json]``: is this machine fit for 1 kHz therapy sessions?

For a clinic's IT: paces a do-nothing 1 kHz loop at the session workers' scheduling next to
the host witness (backend/services/host_witness.py) and says whether a session would have
kept its timing — no stall past the safety watchdog's 20 ms, p99 lateness ≤ 1 ms — and whether
the machine itself paused (a virtual machine's hypervisor, firmware). Exit code 0: fit;
1: not fit (the reasons are printed); 2: bad input.
"""

from __future__ import annotations

import json
from typing import Annotated

import typer

from backend.cli._common import fail

MAX_SECONDS = 3600.0


def register(app: typer.Typer) -> None:
    @app.command("host-check")
    def host_check(
        seconds: Annotated[float, typer.Option(help="how long to measure (s)")] = 60.0,
        as_json: Annotated[bool, typer.Option("--json", help="the figures as JSON")] = False,
    ) -> None:
        """Measure this machine's 1 kHz timing and its pauses; exit 1 when it is not fit."""
        if not 0.1 <= seconds <= MAX_SECONDS:
            fail(
                "host-check", f"--seconds must be between 0.1 and {MAX_SECONDS:.0f}, got {seconds}"
            )
        from backend.services.host_witness import WATCHDOG_LIMIT_S, check_host

        try:
            result = check_host(seconds)
        except ValueError as exc:  # e.g. EXO_REALTIME has a bad value
            fail("host-check", str(exc))
        if as_json:
            typer.echo(json.dumps(result, indent=1))
        else:
            witness = "on" if result["host_witness"] else "off (no SCHED_FIFO)"
            pauses = result["host_pauses_over_watchdog_ms"]
            typer.echo(
                f"{result['ticks']} ticks in {result['seconds']:.1f} s at 1 kHz"
                f" (scheduling {result['realtime']}, host witness {witness})\n"
                f"  tick lateness p50 {result['lateness_p50_ms']:.3f} ms,"
                f" p99 {result['lateness_p99_ms']:.3f} ms, max {result['lateness_max_ms']:.2f} ms\n"
                f"  stalls past the {WATCHDOG_LIMIT_S * 1e3:.0f} ms watchdog:"
                f" {result['stalls_over_watchdog']}"
                + ("" if pauses is None else f"; machine pauses past it: {pauses or 'none'}")
            )
            if result["fit"]:
                typer.echo("fit for 1 kHz sessions")
            else:
                typer.echo("NOT fit for 1 kHz sessions:")
                for reason in result["reasons"]:
                    typer.echo(f"  - {reason}")
        raise typer.Exit(0 if result["fit"] else 1)
