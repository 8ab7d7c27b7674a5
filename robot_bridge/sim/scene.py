"""The simulated world, built identically in the physics client and in the render process.

Table after pr2_gazebo's tabletop demo (top surface at 0.55 m) but sized for the PR2's reach, its
top split by boundary lines into six marked sections (2 rows x 3 columns) as in the paper's study.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path

import pybullet as p

TABLE_TOP_Z = 0.55
TABLE_CENTRE = (0.62, 0.0)
TABLE_SIZE = (0.5, 1.2)  # x (depth), y (width)
TABLE_THICKNESS = 0.04
SECTION_ROWS, SECTION_COLUMNS = 2, 3
LINE_WIDTH = 0.02
SECTION_COLOUR = (0.86, 0.82, 0.72, 1.0)
HIGHLIGHT_COLOUR = (0.35, 0.8, 0.4, 1.0)
TABLE_COLOUR = (0.25, 0.2, 0.15, 1.0)


@dataclass(frozen=True)
class Section:
    """A marked table section: ``number`` 1..6, row 0 nearest the robot, column 0 on its left."""

    number: int
    x_range: tuple[float, float]
    y_range: tuple[float, float]

    def contains(self, x: float, y: float) -> bool:
        return self.x_range[0] <= x <= self.x_range[1] and self.y_range[0] <= y <= self.y_range[1]

    @property
    def centre(self) -> tuple[float, float]:
        return ((self.x_range[0] + self.x_range[1]) / 2, (self.y_range[0] + self.y_range[1]) / 2)


def table_sections() -> list[Section]:
    x0 = TABLE_CENTRE[0] - TABLE_SIZE[0] / 2
    y_left = TABLE_CENTRE[1] + TABLE_SIZE[1] / 2
    depth, width = TABLE_SIZE[0] / SECTION_ROWS, TABLE_SIZE[1] / SECTION_COLUMNS
    sections = []
    for row in range(SECTION_ROWS):
        for column in range(SECTION_COLUMNS):
            xs = (x0 + row * depth, x0 + (row + 1) * depth)
            ys = (y_left - (column + 1) * width, y_left - column * width)
            sections.append(Section(row * SECTION_COLUMNS + column + 1, xs, ys))
    return sections


def section_at(x: float, y: float) -> int | None:
    for section in table_sections():
        if section.contains(x, y):
            return section.number
    return None


@dataclass(frozen=True)
class SceneSpec:
    """Everything needed to rebuild the world in another process (picklable)."""

    robot_urdf: Path
    object_urdfs: tuple[Path, ...]
    object_names: tuple[str, ...]


@dataclass
class Scene:
    client: int
    robot: int
    table: int
    section_plates: list[int]
    objects: list[int]
    links: dict[str, int] = field(default_factory=dict)
    joints: dict[str, int] = field(default_factory=dict)


def build_scene(client: int, spec: SceneSpec, with_floor: bool = True) -> Scene:
    """Load robot, table, section plates and objects into ``client``; objects at the origin.

    The render process builds it without the floor: TinyRenderer draws a visual-less body's
    collision shape, and a floor that large costs more than everything else in the frame.
    """
    p.setGravity(0, 0, -9.81, physicsClientId=client)
    if with_floor:
        ground = p.createCollisionShape(p.GEOM_BOX, halfExtents=[10, 10, 0.01], physicsClientId=client)
        p.createMultiBody(0, ground, -1, [0, 0, -0.01], physicsClientId=client)
    robot = p.loadURDF(str(spec.robot_urdf), [0, 0, 0], useFixedBase=True, flags=p.URDF_USE_INERTIA_FROM_FILE, physicsClientId=client)
    links = {"base_footprint": -1}
    joints = {}
    for index in range(p.getNumJoints(robot, physicsClientId=client)):
        info = p.getJointInfo(robot, index, physicsClientId=client)
        joints[info[1].decode()] = index
        links[info[12].decode()] = index
    table = _table(client)
    plates = []
    for section in table_sections():
        (x0, x1), (y0, y1) = section.x_range, section.y_range
        half = [(x1 - x0 - LINE_WIDTH) / 2, (y1 - y0 - LINE_WIDTH) / 2, 0.0005]
        visual = p.createVisualShape(p.GEOM_BOX, halfExtents=half, rgbaColor=SECTION_COLOUR, physicsClientId=client)
        plates.append(p.createMultiBody(0, -1, visual, [(x0 + x1) / 2, (y0 + y1) / 2, TABLE_TOP_Z + 0.0006], physicsClientId=client))
    objects = [p.loadURDF(str(path), [0, 0, -1], physicsClientId=client) for path in spec.object_urdfs]
    return Scene(client, robot, table, plates, objects, links, joints)


def _table(client: int) -> int:
    half_top = [TABLE_SIZE[0] / 2, TABLE_SIZE[1] / 2, TABLE_THICKNESS / 2]
    top_z = TABLE_TOP_Z - TABLE_THICKNESS / 2
    leg_length = TABLE_TOP_Z - TABLE_THICKNESS
    collision = p.createCollisionShape(p.GEOM_BOX, halfExtents=half_top, physicsClientId=client)
    visual = _boundary_lines(client)
    leg_collision = p.createCollisionShape(p.GEOM_CYLINDER, radius=0.02, height=leg_length, physicsClientId=client)
    leg_visual = p.createVisualShape(p.GEOM_CYLINDER, radius=0.02, length=leg_length, rgbaColor=TABLE_COLOUR, physicsClientId=client)
    dx, dy = TABLE_SIZE[0] / 2 - 0.04, TABLE_SIZE[1] / 2 - 0.04
    legs = [[sx * dx, sy * dy, -TABLE_THICKNESS / 2 - leg_length / 2] for sx in (-1, 1) for sy in (-1, 1)]
    table = p.createMultiBody(
        0, collision, visual, [TABLE_CENTRE[0], TABLE_CENTRE[1], top_z],
        linkMasses=[0] * 4, linkCollisionShapeIndices=[leg_collision] * 4, linkVisualShapeIndices=[leg_visual] * 4,
        linkPositions=legs, linkOrientations=[[0, 0, 0, 1]] * 4, linkInertialFramePositions=[[0, 0, 0]] * 4,
        linkInertialFrameOrientations=[[0, 0, 0, 1]] * 4, linkParentIndices=[0] * 4, linkJointTypes=[p.JOINT_FIXED] * 4,
        linkJointAxis=[[0, 0, 1]] * 4, physicsClientId=client,
    )
    p.changeDynamics(table, -1, lateralFriction=0.8, physicsClientId=client)
    p.changeVisualShape(table, -1, rgbaColor=TABLE_COLOUR, physicsClientId=client)
    return table


def _boundary_lines(client: int) -> int:
    """The table top's visual is only its boundary lines (and edges): the section plates fill the
    rest, so TinyRenderer never draws the top twice (a third of a 640x480 frame's time)."""
    depth, width = TABLE_SIZE
    height = TABLE_THICKNESS + 0.0006
    z = 0.0003  # top flush with the section plates
    boxes: list[tuple[list[float], list[float]]] = []
    for column in range(SECTION_COLUMNS + 1):  # lines running away from the robot
        y = width / 2 - column * width / SECTION_COLUMNS
        boxes.append(([0.0, y, z], [depth / 2 + LINE_WIDTH / 2, LINE_WIDTH / 2, height / 2]))
    for row in range(SECTION_ROWS + 1):  # lines across
        x = -depth / 2 + row * depth / SECTION_ROWS
        boxes.append(([x, 0.0, z], [LINE_WIDTH / 2, width / 2 + LINE_WIDTH / 2, height / 2]))
    visual = p.createVisualShapeArray(
        shapeTypes=[p.GEOM_BOX] * len(boxes), halfExtents=[half for _, half in boxes],
        visualFramePositions=[centre for centre, _ in boxes], physicsClientId=client,
    )
    return visual


def set_highlight(scene: Scene, section: int | None) -> None:
    for number, plate in enumerate(scene.section_plates, start=1):
        colour = HIGHLIGHT_COLOUR if number == section else SECTION_COLOUR
        p.changeVisualShape(plate, -1, rgbaColor=colour, physicsClientId=scene.client)
