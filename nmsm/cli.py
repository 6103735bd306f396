"""The ``nmsm`` command.

    nmsm book [--jobs N] [--no-execute]
                                      execute every chapter (N kernels at once, default
                                      all cores) and build the HTML book
    nmsm template PHASE [--example]   print a commented settings file for PHASE (with
                                      --example: the sample subject's file for PHASE)
    nmsm PHASE settings.toml          run PHASE with those settings
                                      (optimal control: track, verify, design; tracking = track)
                                      (modeled foot contact: contact_results = the
                                      GCP results folders; see nmsm template track)
    nmsm run FOLDER [--dry-run] [--force]
                                      run the settings files NN_<phase>*.toml of FOLDER in
                                      order, skipping phases whose results are complete and
                                      current (see examples/uf_subject_3/README.md)
    nmsm convert SETTINGS.xml [-o OUT.toml]
                                      an NMSM Pipeline JMP/MTP/NCP/GCP settings file as nmsm
                                      TOML, naming every element that has no counterpart
    nmsm convert RESULTS_FOLDER -o OUT.osimx
                                      an nmsm MTP, NCP or GCP result as an NMSM Pipeline .osimx
    nmsm view MODEL [--motion F] ...  open a live 3D viewer (see nmsm.viewer)
    nmsm view --result FOLDER ...     a treatment-optimization result against the experiment
    nmsm phases                       list the phases available in this installation
    nmsm lab [DIR] [--check]          open the chapters live in JupyterLab (--check: test the set-up)
    nmsm exercises --list | --regenerate | --student DIR   the course's exercises
    nmsm challenge template|check|evaluate|score ...        the Grand Challenge kit
    nmsm sarcoma-sweep DIR [--strengths S1,S2] ...  the sarcoma study's psoas sweep on dask
    nmsm doctor [--data DIR]          check the installation (versions, OpenSim worker, IPOPT, sample data)

Every command answers --help.
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import re
import sys
from pathlib import Path

from .errors import NmsmError

#: phase name on the command line -> module that defines SETTINGS_TEMPLATE and run_settings
PHASES = {
    "preprocess": "nmsm.preprocessing",
    "jmp": "nmsm.jmp",
    "surrogate": "nmsm.surrogate",
    "mtp": "nmsm.mtp",
    "gcp": "nmsm.gcp",
    "ncp": "nmsm.ncp",
    "metabolics": "nmsm.metabolics_phase",
    "tracking": "nmsm.ocp",
    "track": "nmsm.ocp",
    "verify": "nmsm.ocp",
    "design": "nmsm.ocp",
}


#: other commands: name -> "module:function"; the function takes the arguments after the
#: command (a list of str) and returns the exit status
COMMANDS = {
    "run": "nmsm.workflow:main",
    "convert": "nmsm.convert:main",
    "lab": "nmsm.lab:cli_main",
    "exercises": "nmsm.exercises:cli_main",
    "challenge": "nmsm.challenge.cli:cli_main",
    "sarcoma-sweep": "nmsm.sarcoma_sweep:cli_main",
    "doctor": "nmsm.doctor:cli_main",
}

#: the sample subject's settings files, one per phase (a source checkout's examples/)
EXAMPLES = Path(__file__).resolve().parent.parent / "examples" / "uf_subject_3"

HELP = ("-h", "--help")

#: a workflow settings file: NN_<phase>[_<what>].toml
WORKFLOW_FILE = re.compile(r"^(\d+)_([A-Za-z]+)(?:_[\w-]+)?\.toml$")


def phase_of(path) -> str | None:
    """The phase a workflow settings file runs (``04_mtp.toml`` -> ``"mtp"``), or None when
    the name does not follow ``NN_<phase>[_<what>].toml``."""
    m = WORKFLOW_FILE.match(Path(path).name)
    return m.group(2) if m and m.group(2) in PHASES else None


def available_phases() -> dict:
    out = {}
    for name, module in PHASES.items():
        if importlib.util.find_spec(module) is None:
            continue
        mod = importlib.import_module(module)
        if hasattr(mod, "SETTINGS_TEMPLATE") and hasattr(mod, "run_settings"):
            out[name] = mod
    return out


def template(name: str, mod=None) -> str:
    """The settings template of phase ``name`` (a module may serve several phases through
    a ``TEMPLATES`` dict)."""
    mod = _phase(name) if mod is None else mod
    return getattr(mod, "TEMPLATES", {}).get(name, mod.SETTINGS_TEMPLATE)


_template = template  # old name


def run_phase(name: str, settings_path, mod=None):
    """Read ``settings_path`` with phase ``name``'s template and run the phase; returns
    what the phase's ``run_settings`` returns."""
    from .settings import load_settings

    mod = _phase(name) if mod is None else mod
    settings = load_settings(settings_path, template(name, mod))
    if name in getattr(mod, "TEMPLATES", {}):
        return mod.run_settings(settings, Path(settings_path), phase=name)
    return mod.run_settings(settings, Path(settings_path))


def _phase(name: str):
    phases = available_phases()
    if name not in phases:
        known = ", ".join(sorted(phases)) or "(none)"
        raise NmsmError(f"unknown phase '{name}' (available: {known})")
    return phases[name]


def example_files(phase: str) -> list:
    """The sample subject's settings files for ``phase`` (``NN_<phase>[_<what>].toml`` in
    ``examples/uf_subject_3`` of a source checkout), in workflow order."""
    if not EXAMPLES.is_dir():
        raise NmsmError(f"{EXAMPLES}: the examples folder is not here; --example needs a "
                        "source checkout of nmsm (the examples use the sample data in data/)")
    files = [p for p in sorted(EXAMPLES.glob("*.toml")) if phase_of(p) == phase]
    if not files and phase == "tracking":
        files = [p for p in sorted(EXAMPLES.glob("*.toml")) if phase_of(p) == "track"]
    if not files:
        raise NmsmError(f"{EXAMPLES}: no example settings file for phase '{phase}'")
    return files


def _phase_help(name: str, mod) -> str:
    lines = [f"usage: nmsm {name} SETTINGS.toml", ""]
    header = [ln for ln in template(name, mod).strip().splitlines() if ln.startswith("#")]
    head = []
    for ln in header:           # the template's opening comment block
        if head and not ln.startswith("#"):
            break
        head.append(ln)
    lines += [ln.lstrip("# ").rstrip() for ln in head[:6]]
    lines += ["", f"Every key with its default: nmsm template {name}",
              f"The sample subject's file:  nmsm template {name} --example"]
    return "\n".join(lines)


def _template_command(rest: list) -> None:
    parser = argparse.ArgumentParser(
        prog="nmsm template", description="print a commented settings file for PHASE: every "
        "key with its default (or, with --example, the sample subject's file for PHASE, "
        "from a source checkout's examples/uf_subject_3)")
    parser.add_argument("phase", help="one of: " + ", ".join(available_phases()))
    parser.add_argument("--example", action="store_true",
                        help="print the sample subject's settings file(s) for PHASE")
    args = _parse(parser, rest, "usage: nmsm template PHASE [--example]")
    mod = _phase(args.phase)
    if not args.example:
        print(template(args.phase, mod).strip())
        return
    files = example_files(args.phase)
    for i, path in enumerate(files):
        if len(files) > 1:
            print(("\n" if i else "") + f"# ---- {path.name}")
        print(path.read_text().strip())


def _parse(parser, rest, usage):
    """``parser.parse_args(rest)``; a usage error becomes an NmsmError (``--help`` still
    exits with status 0 after printing)."""
    try:
        return parser.parse_args(rest)
    except SystemExit as exc:
        if exc.code == 0:
            raise
        raise NmsmError(usage) from None


def _book_options(rest: list) -> dict:
    """``nmsm book`` options: ``--jobs N`` (kernels at once), ``--no-execute``."""
    parser = argparse.ArgumentParser(prog="nmsm book", description="execute every chapter "
                                     "and build the HTML book (book/_build/html)")
    parser.add_argument("--jobs", "-j", type=int, default=None,
                        help="chapters executed at once (default: all cores)")
    parser.add_argument("--no-execute", action="store_true",
                        help="render the notebooks as stored, without executing them")
    args = _parse(parser, rest, "usage: nmsm book [--jobs N] [--no-execute]")
    if args.jobs is not None and args.jobs < 1:
        raise NmsmError(f"nmsm book: --jobs must be at least 1 (got {args.jobs})")
    return dict(execute=not args.no_execute, jobs=args.jobs)


def _dispatch(command: str, rest: list) -> int:
    if command == "book":
        from .book import build_book

        build_book(**_book_options(rest))
    elif command == "phases":
        if rest and rest[0] in HELP:
            print("usage: nmsm phases\n\nlist the phases available in this installation "
                  "and the module of each")
            return 0
        if rest:
            raise NmsmError("usage: nmsm phases")
        for name, mod in available_phases().items():
            print(f"{name:12s} {mod.__name__}")
    elif command == "template":
        _template_command(rest)
    elif command == "view":
        from . import viewer

        return viewer.cli_main(rest)
    elif command in COMMANDS:
        module, function = COMMANDS[command].split(":")
        return getattr(importlib.import_module(module), function)(rest)
    else:
        mod = _phase(command)
        if len(rest) == 1 and rest[0] in HELP:
            print(_phase_help(command, mod))
            return 0
        if len(rest) != 1 or rest[0].startswith("-"):
            raise NmsmError(f"usage: nmsm {command} SETTINGS.toml (nmsm {command} --help)")
        run_phase(command, rest[0], mod)
    return 0


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    if not argv or argv[0] in HELP:
        print(__doc__.strip())
        return 0 if argv else 2
    try:
        return _dispatch(argv[0], argv[1:])
    except SystemExit as exc:  # argparse after --help (0) or a usage error it printed
        return exc.code if isinstance(exc.code, int) else 1
    except NmsmError as exc:
        print(f"nmsm: error: {exc}", file=sys.stderr)
        return 1


if __name__ == "__main__":
    sys.exit(main())
