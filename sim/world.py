"""The PyBullet client: a quiet DIRECT connection and the world (ground, gravity, solver settings).

PyBullet writes from C (a build banner on import, messages on connect and texture loading). Commands
of ours that print ``--json`` must keep stdout clean and the CLI quiet, so the import and the
connection run with file descriptors 1 and 2 pointed at ``/dev/null`` and the C stdio buffers flushed
before they are restored.
"""

from __future__ import annotations

import contextlib
import ctypes
import os
import sys
import threading
from collections.abc import Iterator

from sim.config import SimConfig

#: File descriptors are process-wide: two threads redirecting at once would each save the other's
#: ``/dev/null`` as "the original" and leave stdout/stderr silenced for good. One redirect at a time.
_REDIRECT_LOCK = threading.RLock()


@contextlib.contextmanager
def quiet_output() -> Iterator[None]:
    """Send everything written to file descriptors 1 and 2 (C and Python) to ``/dev/null`` for the block.

    Python-level exceptions still propagate; only the bytes written meanwhile are dropped. Thread-safe:
    concurrent callers take turns (other threads' output during the block is dropped too).
    """
    with _REDIRECT_LOCK, _redirected():
        yield


@contextlib.contextmanager
def _redirected() -> Iterator[None]:
    sys.stdout.flush()
    sys.stderr.flush()
    try:
        saved = [os.dup(1), os.dup(2)]
    except OSError:  # no fds 1/2 (embedded interpreters): nothing to silence
        yield
        return
    devnull = os.open(os.devnull, os.O_WRONLY)
    try:
        os.dup2(devnull, 1)
        os.dup2(devnull, 2)
        try:
            yield
        finally:
            sys.stdout.flush()
            sys.stderr.flush()
            _flush_c_stdio()
            os.dup2(saved[0], 1)
            os.dup2(saved[1], 2)
    finally:
        os.close(devnull)
        for fd in saved:
            os.close(fd)


def _flush_c_stdio() -> None:
    """``fflush(NULL)``: write out the C library's buffered output while fd 1 is still redirected."""
    try:
        ctypes.CDLL(None).fflush(None)
    except (OSError, AttributeError):  # pragma: no cover - non-POSIX libc
        pass


with quiet_output():
    import pybullet as p  # imported under the redirect: it prints a banner


class World:
    """One DIRECT physics client, reused for many episodes.

    :meth:`reset` wipes the simulation (``resetSimulation``) and rebuilds the ground and the engine
    settings, so an episode never depends on the ones before it.

    Args:
        config: Physics settings applied at every reset.
    """

    def __init__(self, config: SimConfig) -> None:
        self.config = config
        with quiet_output():
            self.client = p.connect(p.DIRECT)
        if self.client < 0:
            raise RuntimeError("could not start a PyBullet DIRECT client")
        self.ground_id = -1

    def reset(self, *, ground_visual: bool = False) -> None:
        """Empty the world, apply the physics settings and add the ground plane at z = 0.

        Args:
            ground_visual: Also give the ground a checkered visual (for rendering; no effect on physics).
        """
        cfg, cid = self.config, self.client
        p.resetSimulation(physicsClientId=cid)
        p.setGravity(0.0, 0.0, -cfg.gravity_m_s2, physicsClientId=cid)
        p.setTimeStep(cfg.time_step_s, physicsClientId=cid)
        p.setPhysicsEngineParameter(
            fixedTimeStep=cfg.time_step_s,
            numSubSteps=0,
            numSolverIterations=cfg.solver_iterations,
            deterministicOverlappingPairs=int(cfg.deterministic_overlapping_pairs),
            physicsClientId=cid,
        )
        shape = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=cid)
        visual = _ground_visual(cid) if ground_visual else -1
        self.ground_id = p.createMultiBody(
            baseMass=0.0, baseCollisionShapeIndex=shape, baseVisualShapeIndex=visual, physicsClientId=cid
        )
        p.changeDynamics(
            self.ground_id, -1, lateralFriction=cfg.ground_friction, restitution=0.0, physicsClientId=cid
        )

    def close(self) -> None:
        """Disconnect the client (idempotent)."""
        if self.client >= 0:
            with contextlib.suppress(Exception):
                p.disconnect(physicsClientId=self.client)
            self.client = -1

    def __enter__(self) -> World:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()


def _ground_visual(cid: int) -> int:
    """A 200 m checkered floor (PyBullet's bundled ``plane100.obj``: 2 m tiles), or -1 if unavailable."""
    try:
        import pybullet_data
    except ImportError:  # pragma: no cover - pybullet_data ships with pybullet
        return -1
    path = os.path.join(pybullet_data.getDataPath(), "plane100.obj")
    if not os.path.exists(path):  # pragma: no cover
        return -1
    with quiet_output():
        return p.createVisualShape(p.GEOM_MESH, fileName=path, meshScale=[1.0, 1.0, 1.0], physicsClientId=cid)
