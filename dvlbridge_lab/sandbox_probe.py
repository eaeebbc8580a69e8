"""What a process may do, as JSON on stdout: run by ``dvlbridge sandbox-run --probe PATH...``.

Each PATH is tried for writing (a file is created, one is replaced atomically,
both are removed); the report
also holds the process's identity, its seccomp and privilege state from
/proc, its scheduling, a mapping both writable and executable, socket
families and a system call that the unit refuses.
"""

from __future__ import annotations

import errno
import json
import mmap
import os
import socket
import sys
import uuid
from pathlib import Path
from typing import Any

from dvlbridge.runtime.signing_state import write_atomically
from dvlbridge_lab.sandbox import PR_GET_MDWE, PR_GET_NO_NEW_PRIVS, iter_status, prctl

#: Families the probe tries to open a socket of.
FAMILIES = ("AF_UNIX", "AF_INET", "AF_INET6", "AF_NETLINK", "AF_PACKET")


def _outcome(err: OSError | None) -> str:
    return "ok" if err is None else errno.errorcode.get(err.errno or 0, str(err.errno))


def try_write(directory: str) -> str:
    """Make a folder in ``directory``, a file in it (as a recorder would) and replace a file
    atomically (as the signing state is saved), then remove them."""
    folder = Path(directory) / f".probe-{uuid.uuid4().hex}"
    try:
        folder.mkdir()
        (folder / "file").write_bytes(b"probe")
        (folder / "file").unlink()
        write_atomically(folder / "state", "probe")
        write_atomically(folder / "state", "probe again")
        (folder / "state").unlink()
        folder.rmdir()
    except OSError as err:
        return _outcome(err)
    return "ok"


def try_socket(family: str) -> str:
    kind = socket.SOCK_RAW if family == "AF_PACKET" else socket.SOCK_DGRAM
    try:
        socket.socket(getattr(socket, family), kind).close()
    except OSError as err:
        return _outcome(err)
    return "ok"


def try_write_execute() -> str:
    prot = mmap.PROT_READ | mmap.PROT_WRITE | mmap.PROT_EXEC
    try:
        mmap.mmap(-1, mmap.PAGESIZE, prot=prot).close()
    except OSError as err:
        return _outcome(err)
    return "ok"


def try_lower_priority() -> str:
    """setpriority(2) is in @resources, which the unit removes from its allow-list."""
    try:
        os.setpriority(os.PRIO_PROCESS, 0, os.getpriority(os.PRIO_PROCESS, 0) + 1)
    except OSError as err:
        return _outcome(err)
    return "ok"


def report(paths: list[str]) -> dict[str, Any]:
    status = dict(iter_status(("NoNewPrivs", "Seccomp", "Seccomp_filters", "CapBnd", "CapEff")))
    return {
        "uid": os.getuid(),
        "gid": os.getgid(),
        "groups": sorted(os.getgroups()),
        "umask": oct(os.umask(0o077)),
        "status": status,
        "no_new_privs": prctl(PR_GET_NO_NEW_PRIVS),
        "mdwe": prctl(PR_GET_MDWE),
        "write": {p: try_write(p) for p in paths},
        "socket": {f: try_socket(f) for f in FAMILIES},
        "write_execute_mapping": try_write_execute(),
        "setpriority": try_lower_priority(),
        "scheduler": {
            "policy": os.sched_getscheduler(0) & ~os.SCHED_RESET_ON_FORK,
            "reset_on_fork": bool(os.sched_getscheduler(0) & os.SCHED_RESET_ON_FORK),
            "priority": os.sched_getparam(0).sched_priority,
            "nice": os.getpriority(os.PRIO_PROCESS, 0),
        },
        "environment": dict(os.environ),
    }


def main() -> int:
    print(json.dumps(report(sys.argv[1:])))
    return 0


if __name__ == "__main__":
    sys.exit(main())
