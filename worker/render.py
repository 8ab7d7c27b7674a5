"""Synthetic crowd data: scanned objects on a table, seen by a PR2's head-mounted Kinect.

Each view drops one object from ``../shared/objects`` with a random orientation onto a table
(top at z = 0.55 m, as the PR2 tabletop demo), lets it settle (random rest pose), places it at a
random position in reach, and renders it with pybullet's TinyRenderer from the head Kinect
(640×480, fx = fy = 525, cx = 319.5, cy = 239.5: the openni driver's defaults, see
``../shared/reference/pr2.md``) looking at the object from a random torso height and head pan.

Imperfections modelled:

- Kinect depth noise: axial σ(z) = 1.2 mm + 1.9 mm·(z − 0.4 m)² (Nguyen, Izadi & Lovell 2012),
  disparity quantisation (1/8 pixel at a 7.5 cm baseline), lateral jitter of ½ pixel, and
  dropped pixels along depth edges;
- lighting: random light direction, colour, ambient/diffuse/specular mix and camera gain;
- segmentation edges: the object mask is randomly eroded or dilated by 1–2 pixels (dilation
  bleeds table pixels into the segment) and a few pixels go missing.

The clouds are written in the camera's optical frame (metres), like a Kinect's, with the object's
pose in that frame recorded so pair labels can be checked against the truth.

Each view's ground truth is written beside it in ``manifest.csv``: ``object_pose`` (the true pose,
object frame → the cloud's frame), ``camera_pose`` (the cloud's frame → the robot base frame, +z
up) and ``rest_pose``, the rest pose the object settled in: an id per object, shared by the views
whose up direction *seen from the object* (``rest_up``, also written) lies within
:data:`REST_POSE_DEGREES` of the first view of that rest pose. An object that settled the same way
up but turned about the vertical keeps its rest pose; one that rolled onto another face gets a new
id. (A round object that rolls settles in a continuum of orientations: its views get many rest poses.)
"""

from __future__ import annotations

import csv
import logging
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from backend.core.csv_safety import guard_record
from crowdgrasp.shared_data import shared_dir

from .perception.cloud import Cloud
from .perception.io import write_pcd

log = logging.getLogger(__name__)

OBJECTS_DIR = shared_dir() / "objects"
WIDTH, HEIGHT = 640, 480
FX = FY = 525.0
CX, CY = 319.5, 239.5
NEAR, FAR = 0.3, 4.0
TABLE_TOP_Z = 0.55
TABLE_CENTRE_X = 0.98
KINECT_BASE_XYZ = np.array([-0.146137, -0.0175, 1.464078])  # rgb_link in base_footprint, torso 0


#: Two settled poses are one rest pose when their up directions in the object frame are this close
#: (the rule :func:`worker.training.rest_poses` groups views by; settling noise stays well under it).
REST_POSE_DEGREES = 8.0


def rest_up(object_pose: np.ndarray, camera_pose: np.ndarray) -> np.ndarray:
    """The up direction (world +z) in the object's frame, from its pose in the camera frame and the
    camera's pose in the world: what distinguishes one rest pose from another."""
    object_world = np.asarray(camera_pose) @ np.asarray(object_pose)
    up = object_world[:3, :3].T @ np.array([0.0, 0.0, 1.0])
    return up / np.linalg.norm(up)


def rest_pose_ids(ups: list[np.ndarray], degrees: float = REST_POSE_DEGREES) -> list[int]:
    """A rest-pose id (0, 1, ...) per up direction: each new direction farther than ``degrees`` from
    every earlier rest pose's first direction starts a new rest pose (greedy, in order)."""
    bound = float(np.cos(np.radians(degrees)))
    firsts: list[np.ndarray] = []
    ids = []
    for up in ups:
        u = np.asarray(up, dtype=np.float64)
        match = next((k for k, f in enumerate(firsts) if float(np.dot(f, u)) > bound), None)
        if match is None:
            firsts.append(u)
            match = len(firsts) - 1
        ids.append(match)
    return ids


def list_objects(objects_dir: Path = OBJECTS_DIR) -> list[str]:
    """Names of the object folders that hold a ``model.urdf``."""
    return sorted(p.parent.name for p in Path(objects_dir).glob("*/model.urdf"))


@dataclass
class RenderedView:
    label: str
    cloud: Cloud
    object_pose: np.ndarray  # object frame -> camera optical frame
    camera_pose: np.ndarray  # camera optical frame -> world (robot base) frame


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """Optical-frame pose (z forward, x right, y down) at ``eye`` looking at ``target``."""
    z = target - eye
    z /= np.linalg.norm(z)
    x = np.cross(z, [0.0, 0.0, 1.0])
    x /= np.linalg.norm(x)
    y = np.cross(z, x)
    t = np.eye(4)
    t[:3, 0], t[:3, 1], t[:3, 2], t[:3, 3] = x, y, z, eye
    return t


def _projection() -> list[float]:
    # OpenGL projection matching the pinhole intrinsics (principal point off-centre by half a pixel)
    l_, r_ = -CX * NEAR / FX, (WIDTH - CX) * NEAR / FX
    b_, t_ = -(HEIGHT - CY) * NEAR / FY, CY * NEAR / FY
    m = np.zeros((4, 4))
    m[0, 0] = 2 * NEAR / (r_ - l_)
    m[1, 1] = 2 * NEAR / (t_ - b_)
    m[0, 2] = (r_ + l_) / (r_ - l_)
    m[1, 2] = (t_ + b_) / (t_ - b_)
    m[2, 2] = -(FAR + NEAR) / (FAR - NEAR)
    m[2, 3] = -2 * FAR * NEAR / (FAR - NEAR)
    m[3, 2] = -1
    return m.T.ravel().tolist()  # column-major


class TableScene:
    """A pybullet world (DIRECT) with a table; objects are loaded on demand."""

    def __init__(self, objects_dir: Path = OBJECTS_DIR) -> None:
        import pybullet as pb
        self.pb = pb
        self.objects_dir = Path(objects_dir)
        self.client = pb.connect(pb.DIRECT)
        pb.setGravity(0, 0, -9.81, physicsClientId=self.client)
        half = [0.5, 1.0, 0.025]
        col = pb.createCollisionShape(pb.GEOM_BOX, halfExtents=half, physicsClientId=self.client)
        vis = pb.createVisualShape(pb.GEOM_BOX, halfExtents=half, rgbaColor=[0.62, 0.5, 0.38, 1],
                                   physicsClientId=self.client)
        self.table = pb.createMultiBody(0, col, vis, [TABLE_CENTRE_X, 0, TABLE_TOP_Z - 0.025],
                                        physicsClientId=self.client)
        self._bodies: dict[str, int] = {}
        self._proj = _projection()

    def close(self) -> None:
        self.pb.disconnect(self.client)

    def __enter__(self) -> TableScene:
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    def _body(self, name: str) -> int:
        if name not in self._bodies:
            path = self.objects_dir / name / "model.urdf"
            if not path.exists():
                raise FileNotFoundError(f"no object {name!r} in {self.objects_dir}")
            self._bodies[name] = self.pb.loadURDF(str(path), [0, 0, -5], physicsClientId=self.client)
        return self._bodies[name]

    def _settle(self, body: int, xy: np.ndarray, rng: np.random.Generator) -> np.ndarray:
        pb, c = self.pb, self.client
        q = rng.normal(size=4)
        q /= np.linalg.norm(q)
        pb.resetBasePositionAndOrientation(body, [xy[0], xy[1], TABLE_TOP_Z + 0.15], q.tolist(), physicsClientId=c)
        pb.resetBaseVelocity(body, [0, 0, 0], [0, 0, 0], physicsClientId=c)
        for _ in range(400):
            pb.stepSimulation(physicsClientId=c)
            lin, ang = pb.getBaseVelocity(body, physicsClientId=c)
            if _ > 60 and np.linalg.norm(lin) < 1e-3 and np.linalg.norm(ang) < 1e-2:
                break
        pos, orn = pb.getBasePositionAndOrientation(body, physicsClientId=c)
        if pos[2] < TABLE_TOP_Z - 0.05 or abs(pos[0] - TABLE_CENTRE_X) > 0.5 or abs(pos[1]) > 1.0:
            # rolled off the table: put it back upright where it was meant to be
            pb.resetBasePositionAndOrientation(body, [xy[0], xy[1], TABLE_TOP_Z + 0.05], [0, 0, 0, 1], physicsClientId=c)
            for _ in range(120):
                pb.stepSimulation(physicsClientId=c)
            pos, orn = pb.getBasePositionAndOrientation(body, physicsClientId=c)
        m = np.eye(4)
        m[:3, :3] = np.asarray(pb.getMatrixFromQuaternion(orn)).reshape(3, 3)
        m[:3, 3] = pos
        return m

    def render_view(self, name: str, rng: np.random.Generator) -> RenderedView | None:
        """One segmented view of object ``name`` (None if it ended up out of sight)."""
        pb, c = self.pb, self.client
        body = self._body(name)
        xy = np.array([rng.uniform(0.55, 0.85), rng.uniform(-0.3, 0.3)])
        obj_world = self._settle(body, xy, rng)
        torso = rng.uniform(0.0, 0.3)
        eye = KINECT_BASE_XYZ + [0, 0, torso] + rng.normal(0, 0.01, 3)
        target = obj_world[:3, 3] + rng.normal(0, 0.05, 3) * [1, 1, 0.3]
        cam = _look_at(eye, target)
        # pybullet's view matrix is the OpenGL camera (x right, y up, z backwards)
        gl = cam.copy()
        gl[:3, 1] *= -1
        gl[:3, 2] *= -1
        view = np.linalg.inv(gl).T.ravel().tolist()
        light_dir = [rng.uniform(-1, 1), rng.uniform(-1, 1), rng.uniform(0.5, 2.0)]
        light_col = (1.0 - rng.uniform(0, 0.15, 3)).tolist()
        _, _, rgba, zbuf, seg = pb.getCameraImage(
            WIDTH, HEIGHT, view, self._proj, renderer=pb.ER_TINY_RENDERER, lightDirection=light_dir,
            lightColor=light_col, lightAmbientCoeff=float(rng.uniform(0.4, 0.7)),
            lightDiffuseCoeff=float(rng.uniform(0.3, 0.6)), lightSpecularCoeff=float(rng.uniform(0.0, 0.3)),
            shadow=int(rng.integers(0, 2)), physicsClientId=c)
        rgb = np.asarray(rgba, dtype=np.float64).reshape(HEIGHT, WIDTH, 4)[..., :3] / 255.0
        zb = np.asarray(zbuf, dtype=np.float64).reshape(HEIGHT, WIDTH)
        seg = np.asarray(seg).reshape(HEIGHT, WIDTH)
        depth = FAR * NEAR / (FAR - (FAR - NEAR) * zb)
        mask = seg == body
        pb.resetBasePositionAndOrientation(body, [0, 0, -5], [0, 0, 0, 1], physicsClientId=c)
        if mask.sum() < 50:
            return None
        depth, valid = kinect_noise(depth, rng)
        mask = jitter_mask(mask, rng) & valid & (depth > 0.5) & (depth < FAR - 0.1)
        rgb = np.clip(rgb * rng.uniform(0.8, 1.2) + rng.normal(0, 0.01, rgb.shape), 0, 1)
        v, u = np.nonzero(mask)
        z = depth[v, u]
        uu = u + rng.normal(0, 0.5, len(u))
        vv = v + rng.normal(0, 0.5, len(v))
        pts = np.stack([(uu - CX) * z / FX, (vv - CY) * z / FY, z], axis=1)
        cloud = Cloud(pts, rgb[v, u])
        return RenderedView(name, cloud, np.linalg.inv(cam) @ obj_world, cam)


def kinect_noise(depth: np.ndarray, rng: np.random.Generator) -> tuple[np.ndarray, np.ndarray]:
    """Kinect-like depth: axial noise, disparity quantisation, dropouts along depth edges."""
    sigma = 0.0012 + 0.0019 * (depth - 0.4) ** 2
    noisy = depth + rng.normal(0, 1, depth.shape) * sigma
    # disparity d = f·b / z in 1/8 pixel steps
    fb = FX * 0.075
    disp = np.round(fb / noisy * 8) / 8
    noisy = fb / np.maximum(disp, 1e-6)
    gy, gx = np.gradient(depth)
    edge = np.hypot(gx, gy) > 0.02
    valid = ~(edge & (rng.random(depth.shape) < 0.7))
    return noisy, valid


def jitter_mask(mask: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Erode or dilate a segmentation mask by 0–2 pixels and drop ~1% of its pixels."""
    from scipy.ndimage import binary_dilation, binary_erosion
    k = int(rng.integers(-2, 3))
    if k > 0:
        mask = binary_dilation(mask, iterations=k)
    elif k < 0:
        eroded = binary_erosion(mask, iterations=-k)
        mask = eroded if eroded.sum() > 50 else mask
    return mask & (rng.random(mask.shape) > 0.01)


def render_dataset(out_dir: str | Path, objects: list[str] | None = None, views: int = 20, seed: int = 0,
                   objects_dir: Path = OBJECTS_DIR, progress: bool = True) -> Path:
    """Render ``views`` segmented views of each object into ``out_dir`` (dataset folder format).

    Writes ``manifest.csv`` with ``cloud,label,object,object_pose,camera_pose,rest_pose,rest_up``
    (poses as 16 row-major numbers, ``rest_pose`` an id per object, ``rest_up`` three numbers; see
    the module's docstring) and ``clouds/<object>_<k>.pcd`` (binary, ``x y z rgb``).
    """
    from tqdm import tqdm

    out = Path(out_dir)
    (out / "clouds").mkdir(parents=True, exist_ok=True)
    names = objects or list_objects(objects_dir)
    rng = np.random.default_rng(seed)
    rows = []
    with TableScene(objects_dir) as scene:
        bar = tqdm(total=len(names) * views, desc="render", unit="view", disable=not progress)
        for name in names:
            k = 0
            tries = 0
            ups: list[np.ndarray] = []
            while k < views and tries < views * 3:
                tries += 1
                rv = scene.render_view(name, rng)
                if rv is None or len(rv.cloud) < 100:
                    continue
                rel = f"clouds/{name}_{k:02d}.pcd"
                write_pcd(out / rel, rv.cloud)
                ups.append(rest_up(rv.object_pose, rv.camera_pose))
                rows.append({"cloud": rel, "label": name, "object": name,
                             "object_pose": " ".join(f"{x:.6g}" for x in rv.object_pose.ravel()),
                             "camera_pose": " ".join(f"{x:.6g}" for x in rv.camera_pose.ravel()),
                             "rest_up": " ".join(f"{x:.6g}" for x in ups[-1])})
                k += 1
                bar.update(1)
            if k < views:
                log.warning("%s: only %d of %d views rendered", name, k, views)
            for row, rest in zip(rows[len(rows) - len(ups):], rest_pose_ids(ups)):
                row["rest_pose"] = str(rest)
        bar.close()
    with open(out / "manifest.csv", "w", newline="") as f:
        w = csv.DictWriter(f, fieldnames=["cloud", "label", "object", "object_pose", "camera_pose", "rest_pose",
                                           "rest_up"])
        w.writeheader()
        w.writerows(guard_record(row) for row in rows)
    log.info("rendered %d views of %d objects into %s", len(rows), len(names), out)
    return out


# --- the renderer's ground truth, applied to a build -----------------------------------------------

#: A merge is right when the target's points, placed by the merge, lie on the object's true surface
#: in the base's frame: mean distance <= 1 v and 90th percentile <= 2.5 v, or, for a view whose own
#: points lie further off than that even at its true pose (depth noise, table pixels bled into the
#: segment), no more than 0.25 v (mean) and 1 v (90th percentile) further off than they lie there.
#: The margins are under what the absolute bound leaves a typical view (its points at the true pose:
#: mean 0.66 v, p90 1.31 v), so a noisy view is held to a stricter registration, not a looser one.
#: The rule labels the merge classifier's training pairs too (:mod:`worker.training`); symmetric
#: objects aligned up to their symmetry count as right, as a person judging the merge would see them.
SURFACE_MEAN_FACTOR = 1.0
SURFACE_P90_FACTOR = 2.5
NOISE_MEAN_MARGIN_FACTOR = 0.25
NOISE_P90_MARGIN_FACTOR = 1.0


def surface_verdict(placed: np.ndarray, at_truth: np.ndarray, voxel: float) -> bool:
    """True (a right merge) when ``placed``, the target's distances to the true surface as the merge
    put its points, meet the bounds above; ``at_truth`` are the same points' distances at their true
    pose (the floor the view's own noise sets)."""
    mean_bound = max(SURFACE_MEAN_FACTOR * voxel, float(at_truth.mean()) + NOISE_MEAN_MARGIN_FACTOR * voxel)
    p90_bound = max(SURFACE_P90_FACTOR * voxel, float(np.percentile(at_truth, 90)) + NOISE_P90_MARGIN_FACTOR * voxel)
    return float(placed.mean()) <= mean_bound and float(np.percentile(placed, 90)) <= p90_bound


@dataclass(frozen=True)
class ViewTruth:
    """What the renderer knows of one view: its true pose (object frame -> cloud frame) and rest pose."""

    object_pose: np.ndarray
    rest_pose: str


class MergeJudge:
    """Judges a build's accepted merges against the renderer's ground truth.

    ``truth`` maps view ids to :class:`ViewTruth`; ``clouds`` maps view ids to the views' clouds as
    the build prepared them (downsampled to ``voxel``: the points the registration moved).
    """

    def __init__(self, truth: dict[str, ViewTruth], clouds: dict[str, Cloud], voxel: float,
                 objects_dir: Path = OBJECTS_DIR) -> None:
        self.truth, self.clouds, self.voxel, self.objects_dir = truth, clouds, voxel, Path(objects_dir)
        self._surfaces: dict[str, np.ndarray] = {}

    def _surface(self, label: str) -> np.ndarray:
        if label not in self._surfaces:
            from .training import surface_samples  # training imports this module

            self._surfaces[label] = surface_samples(label, objects_dir=self.objects_dir)
        return self._surfaces[label]

    def surface_distances(self, decision: dict) -> tuple[np.ndarray, np.ndarray]:
        """Distances from the target node's points to the true surface placed in the base node's frame
        by its first view's true pose: as the decision's registration moved them, and with each target
        view at its own true pose."""
        from scipy.spatial import cKDTree

        label = decision["label"]
        root = decision["base_views"][0]
        to_base = np.asarray(root["transform"]) @ self.truth[root["view_id"]].object_pose
        surface = cKDTree(self._surface(label) @ to_base[:3, :3].T + to_base[:3, 3])
        views = decision["target_views"]
        moved = [self.clouds[v["view_id"]].transformed(np.asarray(decision["transformation"]) @ np.asarray(v["transform"])).points
                 for v in views]
        true = [self.clouds[v["view_id"]].transformed(to_base @ np.linalg.inv(self.truth[v["view_id"]].object_pose)).points
                for v in views]
        return surface.query(np.vstack(moved))[0], surface.query(np.vstack(true))[0]

    def is_wrong(self, decision: dict) -> bool:
        """True when the merge puts the target off the object's true surface (see :func:`surface_verdict`)."""
        placed, at_truth = self.surface_distances(decision)
        return not surface_verdict(placed, at_truth, self.voxel)

    def judge(self, decisions: list[dict]) -> dict:
        """``{"accepted", "wrong", "wrong_merge_rate", "wrong_pairs"}`` over the accepted decisions that
        were made into merges (``decision["merged"]``; every accepted one when that key is absent)."""
        merged = [d for d in decisions if d.get("merged", d["accepted"])]
        wrong = [d for d in merged if self.is_wrong(d)]
        return {"accepted": len(merged), "wrong": len(wrong),
                "wrong_merge_rate": len(wrong) / len(merged) if merged else 0.0,
                "wrong_pairs": [(d["base"], d["target"]) for d in wrong]}


def models_per_rest_pose(models: list, truth: dict[str, ViewTruth], train_views: dict[str, list[str]]) -> dict[str, float]:
    """Per label, the models built over the rest poses its training views cover (1.0 is the ideal:
    one model per rest pose). ``models`` are :class:`~worker.perception.builder.ObjectModel`s,
    ``train_views[label]`` the view ids the build had."""
    out = {}
    for label, views in train_views.items():
        poses = {truth[v].rest_pose for v in views if v in truth}
        if poses:
            out[label] = sum(m.label == label for m in models) / len(poses)
    return out


def truth_from_manifest(rows: list[tuple[str, dict]]) -> dict[str, ViewTruth]:
    """``{view_id: ViewTruth}`` from ``(view_id, manifest row)`` pairs; empty unless every row has an
    ``object_pose`` and a ``rest_pose`` (the keys that need the truth appear only then)."""
    out = {}
    for vid, row in rows:
        pose, rest = (row.get("object_pose") or "").split(), (row.get("rest_pose") or "").strip()
        if len(pose) != 16 or not rest:
            return {}
        out[vid] = ViewTruth(np.array([float(x) for x in pose]).reshape(4, 4), rest)
    return out
