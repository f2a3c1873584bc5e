"""PegTransfer scene geometry: peg board, pegs and triangular blocks, built in code.

All lengths are world units, i.e. SurRoL's metres x S (S = 5). Facts taken from SurRoL (peg
positions, board pose, block size, masses, friction) come from its `tasks/peg_transfer.py` and
`assets/` (peg_board, block); the shapes are our own: the block is a triangular prism with a
hexagonal through-hole, made of six convex pieces (one per side of the hole) so that a peg
really passes through it.
"""

from __future__ import annotations

import math
import os
import tempfile

import numpy as np
import pybullet as p

SCALE = 5.0

# Peg board (base box 0.103 x 0.154 x 0.022 unscaled); the pegs stand on its top face.
PEG_Z = 3.5405  # peg mid-height (world)
PEG_RADIUS = 0.001 * SCALE
PEG_LENGTH = 0.028 * SCALE
BOARD_HALF = (0.103 * SCALE / 2, 0.154 * SCALE / 2, 0.022 * SCALE / 2)
# SurRoL's PegTransfer.POSE_BOARD z (0.6861 x S) is the centre of the board's collision box, so
# its top face is 0.6861 x S + 0.011 x S; the pegs (mid-height PEG_Z) stand 0.125 proud of it.
BOARD_TOP = 0.6861 * SCALE + BOARD_HALF[2]
PEG_TOP = PEG_Z + PEG_LENGTH / 2
BOARD_CENTER = (2.70, 0.0, BOARD_TOP - BOARD_HALF[2])

_HEX = [(2.585, -0.135), (2.815, -0.135), (2.6425, -0.0354), (2.7575, -0.0354)]
_HEX += [(2.6425, -0.2346), (2.7575, -0.2346)]
# Pegs 0-5: goal grid; pegs 6-11: source hexagon around (2.70, -0.135).
PEG_XY = np.array(
    [(x, y) for y in (0.215, 0.065) for x in (2.6, 2.7, 2.8)] + _HEX, dtype=np.float64
)

# Block: equilateral triangle (circumradius ~10 mm unscaled, corners chamfered), 14.5 mm high,
# hexagonal hole whose flat sides face the triangle's edges.
BLOCK_R = 0.010 * SCALE  # triangle circumradius
BLOCK_R_IN = BLOCK_R / 2  # triangle inradius (edge midpoints)
BLOCK_HEIGHT = 0.0145 * SCALE
BLOCK_HALF_H = BLOCK_HEIGHT / 2
HOLE_R = 0.0048 * SCALE  # hexagon circumradius, as SurRoL's block mesh (inradius HOLE_R cos 30)
CHAMFER = 0.0016 * SCALE  # corner cut along each edge
BLOCK_MASS = 0.01
BLOCK_REST_Z = BOARD_TOP + BLOCK_HALF_H  # centre height of a block resting on the board
# Edge outward normals in the block frame; grasp points sit on the wall centre line.
EDGE_ANGLES = np.radians([-90.0, 30.0, 150.0])
# SurRoL's grasp waypoints sit at the edge midpoints (R/2 from the centre, the wall's outer
# face); there the open inner jaw falls midway between the peg and the hole wall.
WALL_MID_R = BLOCK_R_IN
# The tip goes this far below the top face: with the 0.03 jaws the closed jaws hold the top
# 0.02 of the wall. Measured with the oracle (single, seeds 0-29): 0.010 solved 30/30, 0.012
# 28/30 and 0.014 10/30 (deeper, the open jaws catch the wall and tip the block).
GRASP_DEPTH = 0.010

TARGET_RGBA = (0.85, 0.15, 0.12, 1.0)
DISTRACTOR_RGBA = (0.15, 0.35, 0.85, 1.0)


def _ray_hits_triangle(theta: float) -> float:
    """Distance from the centre to the triangle boundary along direction `theta`."""
    return min(BLOCK_R_IN / math.cos(theta - a) for a in EDGE_ANGLES if math.cos(theta - a) > 1e-9)


def block_pieces() -> list[np.ndarray]:
    """The block's cross-section as six convex polygons [(n_i, 2)], counter-clockwise.

    Piece k is the part of the triangle between hexagon side k and the outer boundary, cut by
    the rays through that side's end points; it is convex because it is the intersection of a
    60-degree wedge, the triangle and the half-plane outside the hexagon side.
    """
    pieces = []
    vertex_angles = [math.pi / 2 + k * 2 * math.pi / 3 for k in range(3)]
    for k in range(6):
        a0, a1 = math.radians(60 * k), math.radians(60 * (k + 1))
        inner = [HOLE_R * np.array([math.cos(a), math.sin(a)]) for a in (a0, a1)]
        outer0 = _ray_hits_triangle(a0) * np.array([math.cos(a0), math.sin(a0)])
        outer1 = _ray_hits_triangle(a1) * np.array([math.cos(a1), math.sin(a1)])
        outer = [outer0]
        for va in vertex_angles:
            d = (va - a0) % (2 * math.pi)
            if 0 < d < a1 - a0:
                v = BLOCK_R * np.array([math.cos(va), math.sin(va)])
                # Chamfer: two points CHAMFER along the edges from the vertex.
                outer += [v + CHAMFER * _unit(outer0 - v), v + CHAMFER * _unit(outer1 - v)]
        outer.append(outer1)
        # inner0 -> outer boundary (increasing angle) -> inner1 is counter-clockwise.
        pieces.append(np.array([inner[0], *outer, inner[1]]))
    return pieces


def _unit(v: np.ndarray) -> np.ndarray:
    return v / np.linalg.norm(v)


def prism_mesh(poly: np.ndarray, half_h: float) -> tuple[list, list, list]:
    """Triangle mesh (vertices, indices, normals) of a convex polygon extruded +-half_h.

    Each face gets its own vertices so that TinyRenderer shades faces flat.
    """
    verts: list[list[float]] = []
    normals: list[list[float]] = []
    idx: list[int] = []
    n = len(poly)

    def face(pts: list[tuple[float, float, float]], normal: tuple[float, float, float]) -> None:
        base = len(verts)
        verts.extend([list(q) for q in pts])
        normals.extend([list(normal)] * len(pts))
        for i in range(1, len(pts) - 1):
            idx.extend([base, base + i, base + i + 1])

    face([(x, y, half_h) for x, y in poly], (0, 0, 1))
    face([(x, y, -half_h) for x, y in poly[::-1]], (0, 0, -1))
    for i in range(n):
        (x0, y0), (x1, y1) = poly[i], poly[(i + 1) % n]
        nx, ny = y1 - y0, -(x1 - x0)
        ln = math.hypot(nx, ny)
        face(
            [(x0, y0, -half_h), (x1, y1, -half_h), (x1, y1, half_h), (x0, y0, half_h)],
            (nx / ln, ny / ln, 0.0),
        )
    return verts, idx, normals


_PIECE_FILES: list[str] = []


def _piece_files() -> list[str]:
    """The six convex pieces written once per process as OBJ files (PyBullet builds compound
    convex shapes only from files)."""
    if not _PIECE_FILES:
        folder = tempfile.mkdtemp(prefix="s2hwm_block_")
        for k, poly in enumerate(block_pieces()):
            verts, idx, _ = prism_mesh(poly, BLOCK_HALF_H)
            path = os.path.join(folder, f"piece{k}.obj")
            with open(path, "w") as f:
                f.writelines(f"v {x:.6f} {y:.6f} {z:.6f}\n" for x, y, z in verts)
                f.writelines(
                    f"f {idx[i] + 1} {idx[i + 1] + 1} {idx[i + 2] + 1}\n"
                    for i in range(0, len(idx), 3)
                )
            _PIECE_FILES.append(path)
    return _PIECE_FILES


def regular_polygon(radius: float, sides: int) -> np.ndarray:
    a = np.arange(sides) * 2 * math.pi / sides
    return radius * np.stack([np.cos(a), np.sin(a)], axis=1)


def prism_visual(client: int, poly: np.ndarray, half_h: float, rgba) -> int:
    """A low-poly visual prism (TinyRenderer's cost grows with the triangle count, and its
    own cylinders are finely tessellated)."""
    v, i, n = prism_mesh(poly, half_h)
    return p.createVisualShape(
        p.GEOM_MESH, vertices=v, indices=i, normals=n, rgbaColor=rgba, physicsClientId=client
    )


def create_block(client: int, rgba: tuple[float, ...]) -> int:
    """One block: a rigid body whose collision shape is the compound of the six convex pieces
    (maximal coordinates, so that a resting block can sleep cheaply)."""
    files = _piece_files()
    col = p.createCollisionShapeArray(
        [p.GEOM_MESH] * len(files), fileNames=files, physicsClientId=client
    )
    verts, idx, normals = [], [], []
    for poly in block_pieces():
        v, i, n = prism_mesh(poly, BLOCK_HALF_H)
        idx += [len(verts) + k for k in i]
        verts += v
        normals += n
    vis = p.createVisualShape(
        p.GEOM_MESH,
        vertices=verts,
        indices=idx,
        normals=normals,
        rgbaColor=rgba,
        physicsClientId=client,
    )
    body = p.createMultiBody(
        baseMass=BLOCK_MASS,
        baseCollisionShapeIndex=col,
        baseVisualShapeIndex=vis,
        basePosition=(0, 0, 10),
        useMaximalCoordinates=True,
        physicsClientId=client,
    )
    p.changeDynamics(
        body,
        -1,
        lateralFriction=1.0,
        spinningFriction=0.001,
        activationState=p.ACTIVATION_STATE_ENABLE_SLEEPING,
        physicsClientId=client,
    )
    return body


def create_board_and_pegs(client: int) -> tuple[int, list[int]]:
    """The board (drawn as a box, no table under it: TinyRenderer's cost grows with the
    pixels drawn), its collision plane and the 12 pegs; returns (board plane, pegs)."""
    # The board is drawn as a box but collides as a plane at its top face: convex-plane contacts
    # are several times cheaper than convex-box ones (blocks cannot fall off it either).
    # (A body without a visual shape would be drawn from its collision shape: a huge plane.)
    plane = p.createCollisionShape(p.GEOM_PLANE, physicsClientId=client)
    box = p.createVisualShape(
        p.GEOM_BOX,
        halfExtents=BOARD_HALF,
        visualFramePosition=(BOARD_CENTER[0], BOARD_CENTER[1], -BOARD_HALF[2]),
        rgbaColor=(0.30, 0.55, 0.35, 1),
        physicsClientId=client,
    )
    board = p.createMultiBody(0, plane, box, (0, 0, BOARD_TOP), physicsClientId=client)
    p.changeDynamics(board, -1, lateralFriction=1.0, physicsClientId=client)
    col = p.createCollisionShape(
        p.GEOM_CYLINDER, radius=PEG_RADIUS, height=PEG_LENGTH, physicsClientId=client
    )
    vis = prism_visual(
        client, regular_polygon(PEG_RADIUS, 8), PEG_LENGTH / 2, (0.92, 0.92, 0.88, 1)
    )
    pegs = []
    for x, y in PEG_XY:
        peg = p.createMultiBody(0, col, vis, basePosition=(x, y, PEG_Z), physicsClientId=client)
        p.changeDynamics(peg, -1, lateralFriction=1.0, physicsClientId=client)
        pegs.append(peg)
    return board, pegs


def grasp_points(pos: np.ndarray, orn: tuple[float, ...]) -> tuple[np.ndarray, np.ndarray]:
    """World grasp points on the three walls [3, 3] and their outward normals [3, 3].

    A grasp point lies on the wall's centre line, GRASP_DEPTH below the block's top face: the
    tool tip (between the jaws) goes there, leaving the V of the open jaws wide at the top face.
    """
    rot = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
    local = np.stack(
        [
            [WALL_MID_R * math.cos(a), WALL_MID_R * math.sin(a), BLOCK_HALF_H - GRASP_DEPTH]
            for a in EDGE_ANGLES
        ]
    )
    normals = np.stack([[math.cos(a), math.sin(a), 0.0] for a in EDGE_ANGLES])
    return pos + local @ rot.T, normals @ rot.T


GOAL_MARKER_RADIUS = 0.003 * SCALE  # SurRoL's sphere.urdf (radius 3 mm, red)
GOAL_MARKER_RGBA = (1.0, 0.0, 0.0, 1.0)
MARKER_PARK = (0.0, 0.0, -10.0)  # out of every view


def create_goal_marker(client: int) -> int:
    """SurRoL's goal sphere (PsmEnv._sample_goal_callback puts it at the goal, the goal peg's
    mid-height): visual only, no collision."""
    vis = p.createVisualShape(
        p.GEOM_SPHERE, radius=GOAL_MARKER_RADIUS, rgbaColor=GOAL_MARKER_RGBA, physicsClientId=client
    )
    return p.createMultiBody(0, -1, vis, basePosition=MARKER_PARK, physicsClientId=client)


def footprint_peg_distance(pos: np.ndarray, orn: tuple[float, ...]) -> float:
    """Smallest xy distance from a peg axis to the block's triangular outline (0 when a peg
    axis is inside the triangle, hole included)."""
    rot = np.array(p.getMatrixFromQuaternion(orn)).reshape(3, 3)
    angles = [math.pi / 2 + k * 2 * math.pi / 3 for k in range(3)]
    corners = np.array([[BLOCK_R * math.cos(a), BLOCK_R * math.sin(a), 0.0] for a in angles])
    tri = (pos + corners @ rot.T)[:, :2]
    best = math.inf
    for q in PEG_XY:
        inside = True
        for i in range(3):
            a, b = tri[i], tri[(i + 1) % 3]
            ab, aq = b - a, q - a
            if ab[0] * aq[1] - ab[1] * aq[0] < 0:
                inside = False
            t = min(max(float(np.dot(aq, ab) / np.dot(ab, ab)), 0.0), 1.0)
            best = min(best, float(np.linalg.norm(aq - t * ab)))
        if inside:
            return 0.0
    return best
