"""A ROS 2 domain id of this process's own on this machine, for test runs and benchmarks.

Two test runs (or a test run and ``make bench``) on one machine must never share a domain: their
simulated robots would answer each other's bridges. A domain is claimed by holding an exclusive
``flock`` on a lock file named after it; the kernel drops the lock when the holder exits, however
it exits, so a crashed run leaves no stale claim behind. Discovery stays on loopback
(``ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST``), so runs on other machines never meet anyway.
"""

from __future__ import annotations

import errno
import fcntl
import logging
import os
import tempfile
from dataclasses import dataclass
from pathlib import Path

log = logging.getLogger(__name__)

# 0 is every ROS 2 tool's default; above 101 Fast DDS's ports (7400 + 250 * id + ...) run into Linux's
# ephemeral port range, where another program's outgoing socket can take them.
FIRST_DOMAIN = 1
LAST_DOMAIN = 101
LOCK_NAME = "crowdgrasp-ros-domain-{id}.lock"


class NoFreeDomain(RuntimeError):
    """Every domain id of the range is claimed by another process on this machine."""


@dataclass
class DomainClaim:
    """A claimed domain id; the claim lasts while ``fd`` is open (``release()`` or process exit)."""

    domain_id: int
    path: Path
    fd: int

    def release(self) -> None:
        if self.fd >= 0:
            os.close(self.fd)  # closing the descriptor drops the flock
            self.fd = -1


def default_lock_dir() -> Path:
    """The machine's temporary directory: every user's runs meet there."""
    return Path(tempfile.gettempdir())


def try_claim(domain_id: int, lock_dir: Path | None = None) -> DomainClaim | None:
    """Claim ``domain_id`` if no other process holds it; None if one does."""
    path = (lock_dir or default_lock_dir()) / LOCK_NAME.format(id=domain_id)
    fd = os.open(path, os.O_RDWR | os.O_CREAT, 0o666)
    try:
        os.fchmod(fd, 0o666)  # another account's run must be able to lock it too (the umask narrows the mode)
    except PermissionError:
        pass  # someone else's file: it already has the mode its creator gave it
    try:
        fcntl.flock(fd, fcntl.LOCK_EX | fcntl.LOCK_NB)
    except OSError as exc:
        os.close(fd)
        if exc.errno in (errno.EWOULDBLOCK, errno.EAGAIN, errno.EACCES):
            return None
        raise
    os.ftruncate(fd, 0)
    os.write(fd, f"{os.getpid()}\n".encode())  # who holds it, for a person looking
    return DomainClaim(domain_id, path, fd)


def claim_domain(lock_dir: Path | None = None, first: int = FIRST_DOMAIN, last: int = LAST_DOMAIN) -> DomainClaim:
    """The first free domain id in ``first..last``, starting at one derived from the pid (so runs
    started together rarely try the same ids first); raises NoFreeDomain when all are claimed."""
    span = last - first + 1
    start = os.getpid() % span
    for step in range(span):
        domain_id = first + (start + step) % span
        claim = try_claim(domain_id, lock_dir)
        if claim is not None:
            log.info("claimed ROS 2 domain %d (%s)", domain_id, claim.path)
            return claim
    raise NoFreeDomain(f"every ROS 2 domain id {first}..{last} is claimed by another process on this machine "
                       f"(lock files {(lock_dir or default_lock_dir()) / LOCK_NAME.format(id='*')})")
