"""Print pip's package sources (index-url, extra-index-url, find-links) as uv arguments, one a line.

pip reads them from its configuration files and ``PIP_*`` variables; uv reads neither, so
``scripts/bootstrap`` passes them on and both installers see the same packages. The files and their
order are pip's (later ones win): global, user, ``PIP_CONFIG_FILE``, the environment's own.
"""

from __future__ import annotations

import configparser
import os
import sys
from pathlib import Path


def _files() -> list[Path]:
    xdg = os.environ.get("XDG_CONFIG_DIRS", "/etc/xdg").split(":")
    home = Path.home()
    files = [Path(d) / "pip" / "pip.conf" for d in xdg] + [Path("/etc/pip.conf")]
    files += [home / ".pip" / "pip.conf",
              Path(os.environ.get("XDG_CONFIG_HOME", home / ".config")) / "pip" / "pip.conf"]
    if os.environ.get("PIP_CONFIG_FILE"):
        files.append(Path(os.environ["PIP_CONFIG_FILE"]))
    files.append(Path(sys.prefix) / "pip.conf")
    return files


def sources() -> dict[str, list[str]]:
    found: dict[str, list[str]] = {}
    for f in _files():
        if not f.is_file():
            continue
        cp = configparser.ConfigParser(interpolation=None)
        cp.read(f)
        for section in ("global", "install"):
            if cp.has_section(section):
                for key in ("index-url", "extra-index-url", "find-links"):
                    if cp.has_option(section, key):
                        found[key] = cp.get(section, key).split()
    for key in ("index-url", "extra-index-url", "find-links"):
        env = os.environ.get("PIP_" + key.upper().replace("-", "_"))
        if env:
            found[key] = env.split()
    return found


def main() -> None:
    for key, values in sources().items():
        for v in values:
            print(f"--{key}")
            print(v)


if __name__ == "__main__":
    main()
