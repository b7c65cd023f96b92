"""The command lines' shared entry: parse a config with tyro, run, and turn bad input into one line.

    if __name__ == "__main__":
        cli.main(run, ExperimentConfig)                      # tyro.cli(ExperimentConfig), then run(cfg)
        cli.main(train, lambda: tyro.extras.overridable_config_cli(presets))

A ValueError, FileNotFoundError or MemoryError (the library's checks: a bad value, a missing file,
a damaged checkpoint, work too large for the device) ends the program with `<program>: error:
<message>` and exit status 2 instead of a traceback; TAPJAX_TRACEBACK=1 shows the traceback too.
Before parsing, a multi-process run is joined when the environment names one (`tapjax.distributed`).
"""

from __future__ import annotations

import os
import sys
from typing import Any, Callable


def main(run: Callable[[Any], Any], config: Any, prog: str | None = None) -> Any:
    """Parses `config` (a dataclass type for tyro.cli, or a zero-argument callable returning the
    parsed config) and returns `run(cfg)`; input errors exit with one line (see the module docstring).
    `prog` names the program in usage lines (its file name in error lines; default: the script's)."""
    import tyro

    named = prog
    prog = os.path.basename(prog or (sys.argv[0] if sys.argv and sys.argv[0] else "tapjax"))
    if prog in ("__main__.py", "-c"):
        prog = "tapjax"
    try:
        from tapjax import distributed

        distributed.initialize_from_env()  # a multi-process run when the environment names one
        cfg = (tyro.cli(config, prog=named) if named else tyro.cli(config)) if isinstance(config, type) else config()
        out = run(cfg)
        distributed.shutdown()
        return out
    except (ValueError, FileNotFoundError, MemoryError) as e:
        if os.environ.get("TAPJAX_TRACEBACK"):
            raise
        print(f"{prog}: error: {e}", file=sys.stderr)
        raise SystemExit(2) from None
