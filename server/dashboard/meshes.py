"""A URDF arm drawn with its visual meshes, through viser's URDF support.

:class:`MeshArm` puts one arm's meshes in a client's scene (``viser.extras.ViserUrdf``, which
reads the URDF and its mesh files with ``yourdfpy`` and ``trimesh``; Collada files need
``pycollada``) and poses them from the arm's joint angles at every frame. The closed-form arms
keep their primitives, and so does a URDF whose links have no mesh files, or any URDF when
those packages are missing (``pip install 'teletune[arms]'`` installs them).

Mesh files are found as the URDF names them: ``package://example-robot-data/...`` through the
installed package (:func:`robots.arms.package_dirs`), other ``package://NAME/...`` next to the
URDF's folder, relative paths from the URDF's folder. A URDF is read once per server (its
meshes take 0.2-2.4 s for the shipped arms here) and shared by the clients; a lock keeps one
client's pose from mixing with another's while its transforms are read.

The arm's joint angles are the model's (:class:`robots.urdf.UrdfRobot`); the joints the model
locks (the Panda's fingers, the SO-101's gripper) are drawn at 0, where the model holds them.

Two levels of detail. ``light`` (the default) draws every mesh of more than ``LIGHT_ABOVE``
faces with a tenth of them (quadric decimation, ``fast-simplification`` through trimesh), each
in its material's main colour: the Panda's 135 000 faces become about 16 000. A browser
without a GPU (software WebGL) draws the full Panda at about one frame a second here, which
makes a drag of a handle lag by a second a step. ``full`` draws the files as they are (the
panel's "Full-detail meshes" box). Where ``fast-simplification`` is missing, both are full.
"""

from __future__ import annotations

import os
import threading
from typing import Any

import numpy as np

Array = np.ndarray

_LOCK = threading.Lock()
_URDFS: dict[tuple[str, bool], Any] = {}
_LOCKS: dict[tuple[str, bool], threading.Lock] = {}
#: the light meshes keep a mesh of up to this many faces as it is, and a larger one with a tenth
LIGHT_ABOVE = 1000


def _resolver(urdf_path: str) -> Any:
    """fname -> a file path, for the mesh file names a URDF gives."""
    folder = os.path.dirname(os.path.abspath(urdf_path))

    def resolve(fname: str) -> str:
        if fname.startswith("package://"):
            rest = fname[len("package://"):]
            if rest.startswith("example-robot-data/"):
                from robots import arms

                return os.path.join(arms.package_dirs()[0], rest)
            return os.path.join(os.path.dirname(folder), rest)
        if fname.startswith("file://"):
            return fname[len("file://"):]
        return fname if os.path.isabs(fname) else os.path.join(folder, fname)

    return resolve


def has_meshes(robot: Any) -> bool:
    """Whether ``robot`` is a URDF arm whose links name mesh files, and the packages that read
    them are installed."""
    path = getattr(robot, "urdf_path", None)
    if getattr(robot, "model", None) is None or not path or not os.path.isfile(path):
        return False
    try:
        import yourdfpy  # noqa: F401
    except ImportError:
        return False
    with open(path, encoding="utf-8", errors="replace") as f:
        return "<mesh" in f.read()


def _urdf(path: str, light: bool = False) -> tuple[Any, threading.Lock]:
    """The URDF at ``path`` with its visual meshes loaded (once per server and level of
    detail; ``light``: see the module docstring), and its lock."""
    import yourdfpy

    key = (path, light)
    with _LOCK:
        hit = _URDFS.get(key)
        if hit is None:
            hit = yourdfpy.URDF.load(path, build_scene_graph=True, load_meshes=True, build_collision_scene_graph=False,
                                     load_collision_meshes=False, filename_handler=_resolver(path))
            if light:
                _lighten(hit.scene)
            _URDFS[key] = hit
            _LOCKS[key] = threading.Lock()
        return hit, _LOCKS[key]


def _lighten(scene: Any) -> None:
    """Each mesh of ``scene`` with more than LIGHT_ABOVE faces replaced by one with a tenth of
    them, in its material's main colour (the decimated mesh has no texture coordinates). Does
    nothing where fast-simplification is missing."""
    import trimesh

    try:
        import fast_simplification  # noqa: F401
    except ImportError:
        return
    for name, mesh in list(scene.geometry.items()):
        n = len(getattr(mesh, "faces", ()))
        if n <= LIGHT_ABOVE:
            continue
        vis = mesh.visual
        material = getattr(vis, "material", None)
        color = getattr(material, "main_color", None) if material is not None else getattr(vis, "main_color", None)
        merged = trimesh.Trimesh(mesh.vertices, mesh.faces, process=True)  # an STL's triangles share no vertices
        small = merged.simplify_quadric_decimation(face_count=n // 10)
        if color is not None:
            small.visual = trimesh.visual.ColorVisuals(small, face_colors=np.asarray(color, np.uint8))
        scene.geometry[name] = small


def faces(path: str, light: bool) -> int:
    """How many faces the arm at ``path`` is drawn with."""
    urdf, _ = _urdf(path, light)
    return int(sum(len(getattr(g, "faces", ())) for g in urdf.scene.geometry.values()))


def _wxyz(A: Array) -> tuple[float, float, float, float]:
    """The unit quaternion (w, x, y, z) of the rotation matrix A."""
    import viser.transforms as tf

    return tuple(float(v) for v in tf.SO3.from_matrix(np.asarray(A, float)).wxyz)  # type: ignore[return-value]


class MeshArm:
    """One URDF arm's visual meshes in a client's scene under ``/{name}/mesh``, placed by the
    arm's display transform (:class:`server.dashboard.views.Placement`)."""

    def __init__(self, client: Any, robot: Any, place: Any, name: str, light: bool = True):
        from viser.extras import ViserUrdf

        self.path = str(robot.urdf_path)
        urdf, self._lock = _urdf(self.path, light)
        self.faces = faces(self.path, light)
        self.root = client.scene.add_frame(f"/{name}/mesh", position=tuple(float(v) for v in place.b),
                                           wxyz=_wxyz(place.A), show_axes=False)
        with self._lock:
            self.view = ViserUrdf(client, urdf, root_node_name=f"/{name}/mesh")
        self.names = tuple(self.view.get_actuated_joint_names())
        # the URDF's actuated joints from the model's joint angles; the others (locked) at 0
        index = {j: i for i, j in enumerate(robot.joint_names)}
        self._take = np.array([index.get(j, -1) for j in self.names], dtype=int)
        self.meshes = len(self.view._meshes)  # ViserUrdf keeps its mesh handles there; it has no public count
        self.update(np.zeros(robot.n))

    def config(self, q: Array) -> Array:
        """The URDF's actuated joint values (len(names),) for the model's joint angles q (n,) [rad]."""
        q = np.asarray(q, float)
        return np.where(self._take >= 0, q[np.maximum(self._take, 0)], 0.0)

    def update(self, q: Array) -> None:
        """Pose the meshes at joint angles q (n,) [rad]."""
        with self._lock:
            self.view.update_cfg(self.config(q))

    def link_pose(self, link: str, q: Array) -> Array:
        """The 4x4 pose of ``link`` in the arm's frame at q, as the meshes are drawn (for tests)."""
        with self._lock:
            urdf = self.view._urdf
            urdf.update_cfg(self.config(q))
            return np.asarray(urdf.get_transform(link, urdf.base_link), float)

    def remove(self) -> None:
        self.root.remove()  # and with it every frame and mesh under it


__all__ = ["LIGHT_ABOVE", "MeshArm", "faces", "has_meshes"]
