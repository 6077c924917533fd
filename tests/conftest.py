"""Shared test helpers."""

import contextlib
import importlib
import io
import types

import pytest


def _run_main(module: str, *args, check: bool = True):
    """``python -m module args`` inside this process (no interpreter start, no second
    import of torch, the kernel's step table built once per process): returns returncode,
    stdout and stderr like `subprocess.run` (argparse errors exit with 2)."""
    out, err = io.StringIO(), io.StringIO()
    with contextlib.redirect_stdout(out), contextlib.redirect_stderr(err):
        try:
            mod = importlib.import_module(module)
            if not hasattr(mod, "main"):  # a package's command line: its __main__ (marl.train)
                mod = importlib.import_module(module + ".__main__")
            code = mod.main([str(a) for a in args])
        except SystemExit as e:
            code = e.code
    r = types.SimpleNamespace(returncode=code, stdout=out.getvalue(), stderr=err.getvalue())
    if check and code != 0:
        raise AssertionError(f"{module} {args} failed ({code}):\n{r.stderr[-3000:]}")
    return r


@pytest.fixture
def run_main():
    """`_run_main`: a command-line entry point called in-process."""
    return _run_main
