"""The ``nmsm`` command.

    nmsm book [--no-execute]          execute every chapter and build the HTML book
    nmsm template PHASE               print a commented settings file for PHASE
    nmsm PHASE settings.toml          run PHASE with those settings
                                      (optimal control: track, verify, design; tracking = track)
                                      (modeled foot contact: contact_results = the
                                      GCP results folders; see nmsm template track)
    nmsm view MODEL [--motion F] ...  open a live 3D viewer (see nmsm.viewer)
    nmsm view --result FOLDER ...     a treatment-optimization result against the experiment
    nmsm phases                       list the phases available in this installation
"""
from __future__ import annotations

import argparse
import importlib
import importlib.util
import subprocess
import sys
import time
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

REPO = Path(__file__).resolve().parent.parent


def available_phases() -> dict:
    out = {}
    for name, module in PHASES.items():
        if importlib.util.find_spec(module) is None:
            continue
        mod = importlib.import_module(module)
        if hasattr(mod, "SETTINGS_TEMPLATE") and hasattr(mod, "run_settings"):
            out[name] = mod
    return out


def _template(name: str, mod) -> str:
    """The settings template of phase ``name`` (a module may serve several phases through
    a ``TEMPLATES`` dict)."""
    return getattr(mod, "TEMPLATES", {}).get(name, mod.SETTINGS_TEMPLATE)


def _run(name: str, mod, settings, path: Path):
    if name in getattr(mod, "TEMPLATES", {}):
        return mod.run_settings(settings, path, phase=name)
    return mod.run_settings(settings, path)


def _phase(name: str):
    phases = available_phases()
    if name not in phases:
        known = ", ".join(sorted(phases)) or "(none)"
        raise NmsmError(f"unknown phase '{name}' (available: {known})")
    return phases[name]


def _generated_book_config(execute: bool) -> Path:
    """``book/_config.yml`` plus what only a build knows: a local MathJax, execution mode.

    MathJax comes from the ``jupyter-server-mathjax`` package (MathJax 2.7 with its fonts)
    and is copied next to the pages, so equations render without a network connection.
    """
    import shutil

    import yaml

    build = REPO / "book" / "_build"
    build.mkdir(parents=True, exist_ok=True)
    config = yaml.safe_load((REPO / "book" / "_config.yml").read_text())
    if not execute:
        config.setdefault("execute", {})["execute_notebooks"] = "off"
    try:
        import jupyter_server_mathjax
    except ImportError:
        print("jupyter-server-mathjax not installed: equations need MathJax from the web")
    else:
        source = Path(jupyter_server_mathjax.__file__).parent / "static"
        static = build / "_local_static"
        target = static / "mathjax"
        if not (target / "MathJax.js").is_file():
            shutil.rmtree(target, ignore_errors=True)
            shutil.copytree(source, target)
        sphinx_config = config.setdefault("sphinx", {}).setdefault("config", {})
        sphinx_config["mathjax_path"] = "mathjax/MathJax.js?config=TeX-AMS-MML_HTMLorMML-full"
        # MathJax 2 configuration equivalent to the MathJax 3 one Jupyter Book uses
        # (myst-nb marks notebook sections tex2jax_ignore and each formula "math")
        sphinx_config["mathjax3_config"] = None
        sphinx_config["mathjax2_config"] = {
            "tex2jax": {
                "inlineMath": [["\\(", "\\)"]],
                "displayMath": [["\\[", "\\]"]],
                "processEscapes": True,
                "processClass": "tex2jax_process|mathjax_process|math|output_area",
                "ignoreClass": "tex2jax_ignore|mathjax_ignore",
            },
            "messageStyle": "none",
        }
        sphinx_config["html_static_path"] = [str(static)]
    path = build / "_config_generated.yml"
    path.write_text(yaml.safe_dump(config, sort_keys=False))
    return path


def build_book(execute: bool = True) -> Path:
    """Build the Jupyter Book (chapters executed) into ``book/_build/html``; return index."""
    import os

    cmd = [
        sys.executable, "-c",
        "import sys; from jupyter_book.cli.main import main; sys.exit(main())",
        "build", str(REPO),
        "--config", str(REPO / "book" / "_config.yml"),
        "--toc", str(REPO / "book" / "_toc.yml"),
        "--path-output", str(REPO / "book"),
        "-W", "-n", "--keep-going",
    ]
    env = dict(os.environ, NMSM_NO_PROGRESS="1")
    config = _generated_book_config(execute)
    cmd[cmd.index("--config") + 1] = str(config)
    t0 = time.perf_counter()
    proc = subprocess.run(cmd, cwd=REPO, env=env)
    elapsed = time.perf_counter() - t0
    index = REPO / "book" / "_build" / "html" / "index.html"
    print(f"book build took {elapsed:.0f} s")
    if proc.returncode != 0:
        raise NmsmError(f"the book build failed (exit code {proc.returncode}); see the log above")
    print(f"book: {index}")
    return index


def main(argv=None) -> int:
    argv = list(sys.argv[1:] if argv is None else argv)
    parser = argparse.ArgumentParser(prog="nmsm", description=__doc__,
                                     formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("command", help="book | template | phases | view | a phase name")
    parser.add_argument("rest", nargs=argparse.REMAINDER)
    if not argv:
        parser.print_help()
        return 2
    args = parser.parse_args(argv[:1])
    rest = argv[1:]
    try:
        if args.command == "book":
            build_book(execute="--no-execute" not in rest)
        elif args.command == "phases":
            for name, mod in available_phases().items():
                print(f"{name:12s} {mod.__name__}")
        elif args.command == "template":
            if len(rest) != 1:
                raise NmsmError("usage: nmsm template PHASE")
            print(_template(rest[0], _phase(rest[0])).strip())
        elif args.command == "view":
            from . import viewer

            return viewer.cli_main(rest)
        else:
            mod = _phase(args.command)
            if len(rest) != 1:
                raise NmsmError(f"usage: nmsm {args.command} settings.toml")
            from .settings import load_settings

            settings = load_settings(rest[0], _template(args.command, mod))
            _run(args.command, mod, settings, Path(rest[0]))
    except NmsmError as exc:
        print(f"nmsm: error: {exc}", file=sys.stderr)
        return 1
    return 0


if __name__ == "__main__":
    sys.exit(main())
