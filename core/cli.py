"""The ``hevo`` command. Start-up imports nothing heavy: each command imports what it needs."""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path
from typing import Any

_SET_HELP = ("override a spec value, KEY.PATH=VALUE (VALUE is YAML: 5, 0.35, unconditional, "
             "[lift, stack], {type: mutate}; B=N keeps the first N training cases); repeat it. "
             "The campaign's name and results_dir get a suffix recording the overrides")


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="hevo",
        description="Evolve the harness of visual-interface robot agents.",
    )
    p.add_argument("--version", action="version", version="hevo 0.1.0")
    sub = p.add_subparsers(dest="cmd", metavar="COMMAND")

    r = sub.add_parser("run", help="run (or resume) a campaign spec")
    r.add_argument("spec", type=Path)
    r.add_argument("--nodes", type=int, default=None,
                   help="held-out nodes: the final champion plus K-1 challengers over the rounds")
    r.add_argument("--live", action="store_true",
                   help="print a URL per running rollout where you can watch its GUI (read-only)")
    r.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=_SET_HELP)

    t = sub.add_parser("try", help="run one rollout with the live view and keep its frames")
    t.add_argument("spec", type=Path)
    t.add_argument("--case", required=True, help="TASK:SEED")
    t.add_argument("--harness", default=None,
                   help="a ref of the spec's harness repository (default: its base ref) or a "
                   "harness folder")
    t.add_argument("--out", type=Path, default=None, help="default: RESULTS_DIR/try/CASE-TIME")
    t.add_argument("--hold", action="store_true", help="keep the live view open until Enter")

    v = sub.add_parser("validate", help="check a spec without running anything")
    v.add_argument("spec", type=Path)
    v.add_argument("--set", action="append", default=[], metavar="KEY=VALUE", help=_SET_HELP)

    sw = sub.add_parser("sweep", help="run (or resume) a study: the cross product of --set "
                        "values x --repeats seeds, each an independent campaign")
    sw.add_argument("spec", type=Path)
    sw.add_argument("--set", action="append", default=[], metavar="KEY=V1,V2",
                    help="an axis: a spec value and the values to sweep (YAML each; commas "
                    "inside [] or {} do not split); B=5,20 sweeps the training batch size")
    sw.add_argument("--repeats", type=int, default=1,
                    help="campaigns per cell, seeds SEED, SEED+1, ... (default 1)")
    sw.add_argument("--parallel", "-j", type=int, default=1,
                    help="campaigns running at once (default 1), each with its spec's executor")
    sw.add_argument("--executor", choices=["ray"], default=None,
                    help="ray: every campaign's rollouts on one shared Ray cluster")
    sw.add_argument("--ray-address", default=None,
                    help="with --executor ray: an existing cluster (default: a local one)")
    sw.add_argument("--ray-cpus", type=int, default=None,
                    help="logical CPUs of the local Ray cluster (default: this machine's)")
    sw.add_argument("--out", type=Path, default=None,
                    help="the sweep directory (default: the spec's results_dir--sweep)")

    s = sub.add_parser("status", help="rounds, decisions and rollouts of a run directory")
    s.add_argument("run_dir", type=Path)
    s.add_argument("--json", action="store_true", help="machine-readable output")

    pl = sub.add_parser("plugins", help="installed plugins: kind, name, distribution, version")
    pl.add_argument("--json", action="store_true", help="machine-readable output")
    sub.add_parser("schema", help="JSON Schema of a campaign spec with the installed plugins")

    i = sub.add_parser("init", help="create a harness repository from a shipped harness")
    i.add_argument("dir", type=Path)
    i.add_argument("--from", dest="template", default="baseline",
                   help="shipped harness name or a harness folder (default: baseline)")

    e = sub.add_parser("eval", help="run harness commits on a case set with task agents; "
                       "report the grid (harness x agent)")
    e.add_argument("spec", type=Path)
    e.add_argument("--harness", "-H", action="append", default=None, metavar="REF",
                   help="branch, tag, commit, or baseline / champion / rN (repeat)")
    e.add_argument("--label", action="append", default=None, metavar="NAME",
                   help="row label per --harness")
    e.add_argument("--agent", "-a", action="append", default=None, metavar="LABEL[=YAML]",
                   help="LABEL='{model: gpt-6-astra}' or LABEL='{type: openai, ...}' (repeat)")
    e.add_argument("--cases", default="heldout", help="train, heldout or TASK:SEED,...")
    e.add_argument("--out", type=Path, default=None, help="default RESULTS_DIR/eval")

    rep = sub.add_parser("report", help="tables and plots of one or more run directories, or "
                         "the aggregates and figures of one or more sweep directories of a spec")
    rep.add_argument("run_dirs", type=Path, nargs="+", metavar="RUN_DIR|SWEEP_DIR")
    rep.add_argument("--out", type=Path, default=None,
                     help="where to write (default: RUN_DIR/report/, or ./report for several)")
    rep.add_argument("--html", action="store_true",
                     help="write the interactive page OUT/index.html instead (lineage, diffs, "
                     "outcomes by case, rollout timelines and frames; works offline)")

    sv = sub.add_parser("serve", help="the report page, served locally and updating while the "
                        "campaign runs (read-only)")
    sv.add_argument("run_dirs", type=Path, nargs="+", metavar="RUN_DIR|SWEEP_DIR")
    sv.add_argument("--port", type=int, default=8765, help="default 8765; 0 picks a free one")
    sv.add_argument("--host", default="127.0.0.1",
                    help="address to bind (default 127.0.0.1: this machine only)")
    sv.add_argument("--live-dir", type=Path, action="append", default=[],
                    help="a folder of live-view announcements besides RUN_DIR/live (repeat)")

    pn = sub.add_parser("plan", help="rollouts a selector needs for a gain, and its "
                        "false-promotion rate, before anything runs")
    pn.add_argument("--selector", default="paired_test",
                    help="champion_challenger, paired_test, sequential or unconditional")
    pn.add_argument("--baseline", type=float, default=0.5, help="champion's success rate")
    pn.add_argument("--gain", type=float, default=0.1, help="smallest gain worth detecting")
    pn.add_argument("--alpha", type=float, default=0.05, help="paired/sequential test level")
    pn.add_argument("--power", type=float, default=0.8, help="power wanted at that gain")
    pn.add_argument("--concentration", type=float, default=None,
                    help="case heterogeneity (Beta concentration); default: independent cases")
    pn.add_argument("--b", type=int, default=None, help="evaluate this B instead of searching")
    pn.add_argument("--block", type=int, default=10, help="sequential: cases per look")
    pn.add_argument("--max-cases", type=int, default=None,
                    help="sequential: most cases per decision (default: the first of 200..1000 "
                    "that reaches the power)")
    pn.add_argument("--sims", type=int, default=2000, help="sequential: simulated decisions")
    pn.add_argument("--json", action="store_true", help="machine-readable output")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    if args.cmd is None:
        _parser().print_help()
        return 0
    from .errors import HevoError

    try:
        return int(_COMMANDS[args.cmd](args) or 0)
    except HevoError as e:
        from rich.console import Console
        from rich.markup import escape

        # the message is text, never markup: "hevo[ray]" or "[lift, stack]" must print as is
        Console(stderr=True, highlight=False).print(f"[bold red]error:[/] {escape(str(e))}",
                                                    markup=True,
                                                    soft_wrap=True)
        return e.exit_code
    except KeyboardInterrupt:
        print("\ninterrupted; run the same command again to resume", file=sys.stderr)
        return 130
    except BrokenPipeError:
        # the reader stopped reading (`hevo plugins | head`): no traceback, and none again when
        # Python flushes stdout at exit (the recipe of the signal module's docs)
        import os

        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1


# --------------------------------------------------------------------------- commands


def cmd_validate(args: argparse.Namespace) -> int:
    from rich.console import Console

    from .plugins import registry
    from .spec import load_spec

    spec = load_spec(args.spec, overrides=args.set)
    registry().check_spec_requirements(spec.plugin_sections())
    c = Console(highlight=False)
    ho = spec.heldout_set()
    c.print(f"[green]ok[/]: {args.spec} — campaign [bold]{spec.name}[/], {spec.rounds} rounds, "
            f"B={len(spec.train_set())} train cases"
            + (f", {len(ho)} held-out" if ho else "") + "; "
            + ", ".join(f"{k}={spec.section(k)['type']}" for k in
                        ("simulator", "interface", "agent", "optimizer", "selector", "executor")))
    if args.set:
        c.print(f"results in {spec.results_dir}")
    return 0


def cmd_run(args: argparse.Namespace) -> int:
    from rich.console import Console

    from .campaign import Campaign
    from .progress import RichReporter
    from .spec import load_spec

    spec = load_spec(args.spec, overrides=args.set)
    console = Console(highlight=False)
    console.print(f"campaign [bold]{spec.name}[/]: {spec.rounds} rounds, B={len(spec.train_set())}"
                  f", selector {spec.selector.type}, results in {spec.results_dir}")
    import contextlib

    live_ctx: Any = contextlib.nullcontext()
    if args.live:
        from .live import live_session

        # in the run's own folder, so `hevo serve RUN_DIR` can link the live views too
        live_ctx = live_session(lambda v: console.print(v.line(), markup=False),
                                d=spec.results_dir / "live")
    with live_ctx, RichReporter(console) as rep:
        result = Campaign(spec, reporter=rep, nodes=args.nodes).run()
    if result.stopped:
        console.print(f"[yellow]stopped:[/] {result.stopped}")
        return 3
    from .status import print_status

    print_status(spec.results_dir, console)
    console.print(f"next: [bold]hevo report {spec.results_dir}[/]")
    return 0


def cmd_status(args: argparse.Namespace) -> int:
    from .status import load_status, print_status

    if args.json:
        print(json.dumps(load_status(args.run_dir), indent=2))
    else:
        print_status(args.run_dir, _console())
    return 0


def _console(full_when_piped: bool = False) -> Any:
    """A console for tables: the terminal's width, or unlimited when piped (rich would cut a
    pipe's lines to 80 columns); ``COLUMNS`` still wins when set, unless ``full_when_piped``
    (a table another program reads, whose cells must never be cut)."""
    import os

    from rich.console import Console

    probe = Console()
    wide = not probe.is_terminal and (full_when_piped or not os.environ.get("COLUMNS"))
    return Console(highlight=False, width=100_000 if wide else None)


def _summary(cls: type) -> str:
    """The first paragraph of a plugin class's docstring, on one line."""
    import inspect

    doc = inspect.getdoc(cls) or ""
    return " ".join(doc.split("\n\n", 1)[0].split())


def cmd_plugins(args: argparse.Namespace) -> int:
    from rich.console import Console
    from rich.table import Table

    from .plugins import KIND_LABEL, registry

    infos = registry().all()
    if args.json:
        print(json.dumps([{"kind": i.kind, "name": i.name, "distribution": i.distribution,
                           "version": i.version, "source": i.source,
                           "class": f"{i.cls.__module__}.{i.cls.__qualname__}",
                           "description": _summary(i.cls), "requires": list(i.cls.requires),
                           "extra": i.cls.extra or None} for i in infos], indent=2))
        return 0
    t = Table()
    t.add_column("kind")
    # a name is what a spec's `type:` takes: never cut, even in a narrow terminal
    t.add_column("name", no_wrap=True, min_width=max((len(i.name) for i in infos), default=4))
    for header in ("distribution", "version", "source"):
        t.add_column(header)
    for info in infos:
        t.add_row(KIND_LABEL.get(info.kind, info.kind), info.name, info.distribution,
                  info.version, info.source)
    c: Console = _console(full_when_piped=True)
    c.print(t)
    return 0


def cmd_schema(args: argparse.Namespace) -> int:
    from .schema import spec_schema

    print(json.dumps(spec_schema(), indent=2))
    return 0


def cmd_init(args: argparse.Namespace) -> int:
    from .harness import init_harness

    sha = init_harness(args.dir, args.template)
    print(f"initialised harness repository {args.dir} ({args.template}) at {sha[:12]}")
    return 0


def cmd_report(args: argparse.Namespace) -> int:
    sweeps = [d for d in args.run_dirs if (d / "sweep.json").is_file()]
    if sweeps and not args.html:
        from .errors import HevoError
        from .sweep import report as sweep_report

        if len(sweeps) < len(args.run_dirs):
            other = next(d for d in args.run_dirs if d not in sweeps)
            raise HevoError(f"{sweeps[0]} is a sweep directory and {other} is not: report "
                            "sweeps alone or together (hevo report SWEEP_DIR [SWEEP_DIR ...] "
                            "--out DIR); a sweep's campaigns are aggregated there")
        sweep_report(args.run_dirs if len(args.run_dirs) > 1 else args.run_dirs[0], args.out)
        return 0
    if args.html:
        from .html_report import print_summary, write_html_report

        print_summary(write_html_report(args.run_dirs, args.out))
        return 0
    from .report import report

    report(args.run_dirs, args.out)
    return 0


def cmd_sweep(args: argparse.Namespace) -> int:
    from rich.console import Console

    from .sweep import Sweep

    console = Console(highlight=False, soft_wrap=True)
    left = Sweep(args.spec, args.set, args.repeats, sweep_dir=args.out, parallel=args.parallel,
                 executor=args.executor, ray_address=args.ray_address, ray_cpus=args.ray_cpus,
                 say=lambda text: console.print(text, markup=False)).run()
    return 1 if left else 0


def cmd_serve(args: argparse.Namespace) -> int:
    from rich.console import Console

    from .serve import serve

    console = Console(highlight=False, soft_wrap=True)

    def ready(srv: Any) -> None:
        console.print(f"serving {len(srv.runs)} run(s) read-only at [bold]{srv.url}[/] "
                      "(Ctrl-C stops)")
        if srv.host not in ("127.0.0.1", "localhost", "::1"):
            console.print(f"[yellow]note:[/] bound to {srv.host}: anyone who can reach this "
                          "machine can read these runs")

    try:
        serve(args.run_dirs, args.host, args.port, args.live_dir, on_ready=ready)
    except KeyboardInterrupt:
        console.print("stopped")
    return 0


def cmd_try(args: argparse.Namespace) -> int:
    from rich.console import Console

    from .models import Case
    from .spec import load_spec
    from .trial import try_case, try_out_dir

    console = Console(highlight=False)
    out = args.out or try_out_dir(load_spec(args.spec).results_dir, Case.parse(args.case))
    def wait_for_enter() -> None:
        input("rollout done; press Enter to close the live view ")

    hold = wait_for_enter if args.hold else None
    r = try_case(args.spec, args.case, args.harness, out,
                 on_view=lambda v: console.print(v.line(), markup=False), hold=hold)
    console.print(f"{r.case.key}: {'success' if r.success else 'failure'} ({r.exit_reason}, "
                  f"{r.tool_calls} tool calls, {r.wall_s:.1f} s); record and {len(r.frames)} "
                  f"frames in {out}")
    return 0


def cmd_eval(args: argparse.Namespace) -> int:
    from rich.console import Console

    from .evaluate import evaluate_grid

    console = Console(highlight=False)

    class _Progress:
        def message(self, text: str) -> None:
            console.print(text, markup=False, soft_wrap=True)

        def rollout_finished(self, label: str, r: Any) -> None:
            console.print(f"  {label} {r.case.key}: {'success' if r.success else 'failure'} "
                          f"({r.exit_reason.value}, {r.wall_s:.0f} s)", markup=False)

    grid = evaluate_grid(args.spec, args.harness, args.agent, cases=args.cases,
                         out_dir=args.out, reporter=_Progress(), labels=args.label)
    console.print(grid.markdown(), markup=False, soft_wrap=True)
    return 3 if grid.stopped else 0


def cmd_plan(args: argparse.Namespace) -> int:
    from .plan import plan, print_plan

    p = plan(args.selector, baseline=args.baseline, gain=args.gain, alpha=args.alpha,
             power=args.power, concentration=args.concentration, b=args.b, block=args.block,
             max_cases=args.max_cases, sims=args.sims)
    if args.json:
        print(json.dumps(p, indent=2))
    else:
        print_plan(p)
    return 0


_COMMANDS: dict[str, Any] = {
    "eval": cmd_eval,
    "plan": cmd_plan,
    "try": cmd_try,
    "run": cmd_run,
    "validate": cmd_validate,
    "status": cmd_status,
    "plugins": cmd_plugins,
    "schema": cmd_schema,
    "init": cmd_init,
    "report": cmd_report,
    "sweep": cmd_sweep,
    "serve": cmd_serve,
}

if __name__ == "__main__":
    sys.exit(main())
