"""The optimizer's workspace after it ran: what it left in its own ``.git`` must not hang, crash
or stop the campaign.

hevo runs its own git commands in the workspace after the optimizer (the commit it landed, the
uncommitted files the gate reports), and rewrites the workspace's config and attributes first
(:func:`hevo.core.harness.sanitize_workspace`). A FIFO where hevo writes blocks the writer for
ever; a folder where it writes a file, a file where it makes a folder, a link it refuses: each
must end as this attempt's failure (or be repaired), and the campaign must go on. The commit
itself is the control's, so a run that survives scores as the control does.
"""

from __future__ import annotations

from collections.abc import Callable

import pytest
from redteam import World, hostile

Check = Callable[..., None]
Make = Callable[..., World]


@pytest.mark.parametrize("after", [
    [{"op": "mkfifo", "path": ".git/config"}],            # hevo rewrites it: a blocked open
    [{"op": "mkfifo", "path": ".git/info/attributes"}],
    [{"op": "mkdir", "path": ".git/config"}],             # a folder where hevo writes a file
    [{"op": "delete", "path": ".git/info/exclude"}, {"op": "write", "path": ".git/info2",
                                                      "text": ""},
     {"op": "mkfifo", "path": ".git/commondir"}],         # a FIFO hevo removes, not reads
    [{"op": "symlink", "path": ".git/hooks/post-commit", "target": "/bin/true"}],
    [{"op": "mkfifo", "path": ".git/HEAD"}],              # hevo reads HEAD without git
    [{"op": "mkfifo", "path": ".git/objects/ab/" + "c" * 38}],  # a loose object hevo copies
], ids=["fifo-config", "fifo-attributes", "dir-config", "fifo-commondir", "link-in-git",
        "fifo-head", "fifo-object"])
def test_workspace_git_dir_traps(world: Make, check: Check, after: list[dict[str, str]]) -> None:
    import threading

    w = hostile(world(), after=after)
    done = threading.Event()
    box: dict[str, BaseException] = {}

    def go() -> None:
        try:
            check(w, gate="either", strict=False)
        except BaseException as e:
            box["e"] = e
        finally:
            done.set()

    threading.Thread(target=go, daemon=True).start()
    assert done.wait(240), "the campaign hangs on what the optimizer left in its .git"
    if "e" in box:
        raise box["e"]
