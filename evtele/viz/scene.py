"""The meshcat scene of one episode: robot, ghost, estimate, trail, goal, cues.

Both the live viewer and the HTML replay draw the same scene (see
docs/VIZ.md for the legend):

- the **true robot** ``x_true`` with the colours of its description;
- the operator's prediction ``x_check`` as a translucent violet **ghost**, a
  second robot instance;
- the robot's estimate ``x_hat`` as a green **marker** at its end-effector;
- a teal **trail** of beads behind the true end-effector;
- the **goal**: a red translucent sphere at the end-effector position of
  ``x_goal``;
- **estimate cue** (gamma_est = 1): a yellow halo flashes at the ghost's
  end-effector while the ghost snaps onto the estimate;
- **policy cue** (gamma_ctrl = 1): a magenta ring flashes around the goal and a
  magenta bead stays on the trail where the policy arrived.

The robot instances use Pinocchio's :class:`~pinocchio.visualize.MeshcatVisualizer`
(any robot with visual geometry: primitives or .dae/.stl/.obj meshes; mesh
data travel inside the meshcat commands, so a static export embeds them).
"""

from __future__ import annotations

import warnings
from collections.abc import Iterable, Sequence
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

with warnings.catch_warnings():
    # meshcat 0.3.2 imports zmq.eventloop.ioloop, deprecated since pyzmq 17
    warnings.filterwarnings("ignore", "zmq.eventloop.ioloop is deprecated", DeprecationWarning)
    import meshcat
    import meshcat.geometry as mg
    import meshcat.transformations as mtf
    from pinocchio.visualize import MeshcatVisualizer

from evtele.errors import EvteleError
from evtele.robot import RobotModel

__all__ = ["Legend", "LEGEND", "EpisodeScene", "RobotInstance", "VizError", "SCENE_ROOT"]

RGBA = tuple[float, float, float, float]

#: meshcat path (below the visualizer root ``/meshcat``) that holds the scene.
SCENE_ROOT = "evtele"


class VizError(EvteleError):
    """The scene cannot be built for this robot (e.g. it has no visual geometry)."""


@dataclass(frozen=True)
class Legend:
    """Colours of the scene, RGBA in [0, 1] (documented in docs/VIZ.md)."""

    ghost: RGBA = (0.55, 0.25, 0.95, 0.35)  # x_check, operator's prediction
    estimate: RGBA = (0.10, 0.80, 0.20, 0.85)  # x_hat, robot's estimate
    trail: RGBA = (0.00, 0.65, 0.65, 1.0)  # true end-effector path
    goal: RGBA = (0.90, 0.10, 0.10, 0.45)  # end-effector position of x_goal
    est_cue: RGBA = (1.00, 0.85, 0.00, 0.55)  # estimate sent
    policy_cue: RGBA = (1.00, 0.00, 0.65, 1.0)  # policy sent

    def rows(self) -> list[tuple[str, RGBA]]:
        """``(label, colour)`` pairs for a legend, in drawing order."""
        return [
            ("x_check: operator's prediction (ghost)", self.ghost),
            ("x_hat: robot's estimate (marker)", self.estimate),
            ("trail of the true end-effector", self.trail),
            ("goal", self.goal),
            ("estimate sent (halo flash)", self.est_cue),
            ("policy sent (ring flash, trail mark)", self.policy_cue),
        ]


LEGEND = Legend()


def _hex(rgba: Sequence[float]) -> int:
    r, g, b = (int(round(255 * float(c))) for c in rgba[:3])
    return (r << 16) | (g << 8) | b


def _material(rgba: RGBA) -> mg.MeshPhongMaterial:
    opacity = float(rgba[3])
    return mg.MeshPhongMaterial(color=_hex(rgba), opacity=opacity, transparent=opacity < 1.0)


class _TintedMeshcatVisualizer(MeshcatVisualizer):
    """Loads Collada meshes as plain geometry, so that a uniform colour applies.

    Pinocchio sends a .dae as a ``_meshfile_object`` whose materials come from
    the file, and the meshcat viewer ignores any material sent with it; the
    ghost needs its translucent colour on every mesh, so .dae files go as
    ``_meshfile`` geometry with the material Pinocchio builds from ``visual_color``.
    """

    def loadMeshFromFile(self, geometry_object):  # type: ignore[no-untyped-def]
        if Path(geometry_object.meshPath).suffix.lower() == ".dae":
            return mg.DaeMeshGeometry.from_file(geometry_object.meshPath)
        return super().loadMeshFromFile(geometry_object)


class RobotInstance:
    """One drawing of the robot under ``/meshcat/evtele/<name>``.

    ``moving`` lists the visual geometries attached to a joint (the others,
    fixed to the world, are placed once); :meth:`placements` gives their world
    poses for a configuration, without the mesh scale, as animation tracks need.
    """

    def __init__(
        self, vis: meshcat.Visualizer, robot: RobotModel, name: str, color: RGBA | None = None
    ) -> None:
        if robot.visual_model is None or robot.visual_model.ngeoms == 0:
            raise VizError(
                f"robot {robot.name!r} has no visual geometry to draw; give a URDF with "
                f"<visual> elements (and meshes that load)"
            )
        self.robot = robot
        self.name = name
        cls = MeshcatVisualizer if color is None else _TintedMeshcatVisualizer
        # collision_model=None: the scene only shows visuals, and skipping the
        # collision meshes halves the size of a static export
        self.viz = cls(robot.model, None, robot.visual_model)
        self.viz.initViewer(viewer=vis)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", UserWarning)  # get_image() probe of old meshcat
            self.viz.loadViewerModel(
                rootNodeName=f"{SCENE_ROOT}/{name}",
                visual_color=None if color is None else list(color),
            )
        gm = robot.visual_model
        self.moving: list[tuple[int, str]] = [
            (gid, self.viz.getViewerNodeName(g, pin.GeometryType.VISUAL))
            for gid, g in enumerate(gm.geometryObjects)
            if g.parentJoint != 0
        ]
        self.paths = [vis[node].path for _, node in self.moving]

    def display(self, q: np.ndarray) -> None:
        """Place the instance at configuration ``q [nq]`` (live drawing)."""
        self.viz.display(np.asarray(q, dtype=float))

    def placements(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """World poses of the moving geometries at ``q``.

        Returns ``positions [G, 3]`` and ``quaternions [G, 4]`` in three.js
        order ``(x, y, z, w)``.
        """
        v = self.viz
        pin.forwardKinematics(v.model, v.data, np.asarray(q, dtype=float))
        pin.updateGeometryPlacements(v.model, v.data, v.visual_model, v.visual_data)
        G = len(self.moving)
        pos = np.empty((G, 3))
        quat = np.empty((G, 4))
        for i, (gid, _) in enumerate(self.moving):
            M = v.visual_data.oMg[gid]
            pos[i] = M.translation
            quat[i] = pin.Quaternion(M.rotation).coeffs()  # x, y, z, w
        return pos, quat


def _torus(major: float, minor: float, n_major: int = 40, n_minor: int = 10) -> mg.Geometry:
    """A ring in the x-y plane (meshcat has no torus primitive)."""
    u = np.linspace(0.0, 2 * np.pi, n_major, endpoint=False)
    w = np.linspace(0.0, 2 * np.pi, n_minor, endpoint=False)
    U, W = np.meshgrid(u, w, indexing="ij")
    rho = major + minor * np.cos(W)
    verts = np.stack([rho * np.cos(U), rho * np.sin(U), minor * np.sin(W)], -1).reshape(-1, 3)
    i, j = np.meshgrid(np.arange(n_major), np.arange(n_minor), indexing="ij")
    a = i * n_minor + j
    b = ((i + 1) % n_major) * n_minor + j
    c = ((i + 1) % n_major) * n_minor + (j + 1) % n_minor
    d = i * n_minor + (j + 1) % n_minor
    faces = np.concatenate([np.stack([a, b, c], -1), np.stack([a, c, d], -1)]).reshape(-1, 3)
    return mg.TriangularMeshGeometry(verts.astype(np.float32), faces.astype(np.uint32))


class EpisodeScene:
    """Builds the static part of the scene and names the nodes that move.

    ``length_m`` is a characteristic size of the robot (the end-effector's
    distance from the base at the start or the goal); markers scale with it.
    Node paths (below ``/meshcat/evtele``): ``robot``, ``ghost`` (the two
    instances), ``estimate``, ``goal``, ``policy_ring``, ``est_halo``,
    ``trail/b<NNNNN>`` (beads), ``trail/p<NNNNN>`` (policy marks).
    """

    def __init__(
        self,
        vis: meshcat.Visualizer,
        robot: RobotModel,
        x_goal: np.ndarray,
        *,
        reference_points: Iterable[np.ndarray] = (),
        legend: Legend = LEGEND,
    ) -> None:
        self.vis = vis
        self.robot = robot
        self.legend = legend
        x_goal = np.asarray(x_goal, dtype=float)
        self.q_goal = x_goal[: robot.nq]
        self.goal_ee = robot.ee_position(self.q_goal)
        pts = [self.goal_ee, *[np.asarray(p, dtype=float) for p in reference_points]]
        self.length_m = max(0.3, *(float(np.linalg.norm(p)) for p in pts))
        L = self.length_m
        self.bead_radius_m = 0.015 * L
        root = vis[SCENE_ROOT]
        self.root = root
        self.true_robot = RobotInstance(vis, robot, "robot")
        self.ghost = RobotInstance(vis, robot, "ghost", legend.ghost)
        root["estimate"].set_object(mg.Sphere(0.045 * L), _material(legend.estimate))
        root["goal"].set_object(mg.Sphere(0.05 * L), _material(legend.goal))
        root["goal"].set_transform(mtf.translation_matrix(self.goal_ee))
        root["policy_ring"].set_object(_torus(0.09 * L, 0.008 * L), _material(legend.policy_cue))
        root["policy_ring"].set_transform(mtf.translation_matrix(self.goal_ee))
        root["policy_ring"].set_property("visible", False)
        root["est_halo"].set_object(mg.Sphere(0.075 * L), _material(legend.est_cue))
        root["est_halo"].set_property("visible", False)
        self.estimate_path = root["estimate"].path
        self.est_halo_path = root["est_halo"].path
        self.policy_ring_path = root["policy_ring"].path
        self._bead_material = _material(legend.trail)
        self._mark_material = _material(legend.policy_cue)

    # ----------------------------------------------------------------- trail
    def add_bead(
        self, index: int, position: np.ndarray, *, visible: bool = True
    ) -> meshcat.path.Path:
        """Create trail bead ``index`` at ``position [3]``; returns its path."""
        node = self.root[f"trail/b{index:05d}"]
        node.set_object(mg.Sphere(self.bead_radius_m), self._bead_material)
        node.set_transform(mtf.translation_matrix(position))
        if not visible:
            node.set_property("visible", False)
        return node.path

    def move_bead(self, index: int, position: np.ndarray) -> None:
        self.root[f"trail/b{index:05d}"].set_transform(mtf.translation_matrix(position))

    def add_policy_mark(
        self, index: int, position: np.ndarray, *, visible: bool = True
    ) -> meshcat.path.Path:
        """A magenta bead on the trail where policy ``index`` arrived."""
        node = self.root[f"trail/p{index:05d}"]
        node.set_object(mg.Sphere(2.2 * self.bead_radius_m), self._mark_material)
        node.set_transform(mtf.translation_matrix(position))
        if not visible:
            node.set_property("visible", False)
        return node.path

    def robot_points(self, qs: Iterable[np.ndarray]) -> np.ndarray:
        """``[N, 3]`` joint origins and end-effector positions over configurations ``qs``."""
        model, data = self.robot.model, self.robot.data
        pts = []
        for q in qs:
            pin.framesForwardKinematics(model, data, np.asarray(q, dtype=float))
            pts += [data.oMi[j].translation.copy() for j in range(1, model.njoints)]
            pts.append(data.oMf[self.robot.ee_frame_id].translation.copy())
        return np.array(pts).reshape(-1, 3)

    # ---------------------------------------------------------------- drawing
    def show_state(self, x_true: np.ndarray, x_hat: np.ndarray, x_check: np.ndarray) -> None:
        """Place robot, ghost and marker (live drawing and the initial pose)."""
        nq = self.robot.nq
        self.true_robot.display(x_true[:nq])
        self.ghost.display(x_check[:nq])
        self.root["estimate"].set_transform(
            mtf.translation_matrix(self.robot.ee_position(x_hat[:nq]))
        )

    def set_cue(self, which: str, visible: bool, position: np.ndarray | None = None) -> None:
        """Show or hide ``"est_halo"`` or ``"policy_ring"`` (live drawing)."""
        node = self.root[which]
        if position is not None:
            node.set_transform(mtf.translation_matrix(position))
        node.set_property("visible", bool(visible))

    def set_camera(self, points: Iterable[np.ndarray]) -> None:
        """Place the default camera so that the base and ``points`` (world, m) are in view.

        meshcat's orbit controls always look at the world origin (the robot's
        base), so only the camera position is set: from above and in front for
        a planar arm, obliquely for a spatial one.
        """
        P = np.array([np.zeros(3), self.goal_ee, *points], dtype=float)
        reach = max(float(np.linalg.norm(P, axis=1).max()), 0.3)
        planar = float(np.ptp(P[:, 2])) < 0.05 * reach
        # a planar arm lies on one side of the base, a spatial one all around it
        direction = np.array([0.3, -0.9, 1.5]) if planar else np.array([1.0, -1.2, 0.7])
        distance = (1.0 * reach + 0.1) if planar else (1.9 * reach + 0.2)
        offset = direction / np.linalg.norm(direction) * distance
        # the camera sits in meshcat's y-up "rotated" frame: (x, y, z)_world -> (x, z, -y)
        self.vis["/Cameras/default/rotated/<object>"].set_property(
            "position", [float(offset[0]), float(offset[2]), float(-offset[1])]
        )
