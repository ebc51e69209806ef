"""A kama.batch runner that does no work, for tests of the engine (kept apart from the test
module so that worker processes import only this)."""

import os
import pathlib


def touch_one(item, out_dir, options):
    """'crash' kills the worker process, 'raise' raises a KeyError, anything else writes a manifest."""
    name = pathlib.Path(item.path).name
    if name == "crash":
        os._exit(7)  # as a crash in native code would
    if name == "raise":
        raise KeyError("a bug")
    out_dir.mkdir(parents=True, exist_ok=True)
    (out_dir / "manifest.json").write_text("{}")
    return {"pid": os.getpid()}
