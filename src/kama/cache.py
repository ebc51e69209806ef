"""Where kama keeps files it builds once (the anny body-model cache)."""

from __future__ import annotations

import os
import pathlib


def cache_dir() -> pathlib.Path:
    """$KAMA_CACHE_DIR, else $XDG_CACHE_HOME/kama, else ~/.cache/kama."""
    env = os.environ.get("KAMA_CACHE_DIR")
    if env:
        return pathlib.Path(env).expanduser()
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = pathlib.Path(xdg).expanduser() if xdg else pathlib.Path.home() / ".cache"
    return base / "kama"
