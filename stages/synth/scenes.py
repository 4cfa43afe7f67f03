"""Scene layouts: a floor plan on a grid, turned into wall segments, boxes and a walking path.

World frame of every synthetic scene: metres, z up, the floor at z = 0. The plan is a grid of cells that
are either free (walkable) or solid; the boundary between the two becomes vertical wall segments whose
height is the solid cell's height. Boxes stand on the floor, and the camera walks a polyline through the
free space.
"""

from __future__ import annotations

from dataclasses import dataclass, field, replace

import numpy as np

from . import textures as tx

MAX_PIECE_M = 3.0
SCENES = ("corridor", "rooms", "outdoor")


@dataclass
class Walls:
    """Vertical wall quads: a 2D segment ``p0 -> p1`` extruded over ``z0 .. z1``.

    ``normal`` points into free space; ``u0`` is the texture offset along the wall (metres);
    ``box`` is the index of the box a face belongs to, or -1 for walls of the plan.
    """

    p0: np.ndarray
    p1: np.ndarray
    z0: np.ndarray
    z1: np.ndarray
    normal: np.ndarray
    material: np.ndarray
    tint: np.ndarray
    u0: np.ndarray
    box: np.ndarray
    poster: np.ndarray  # [N] poster index or -1
    poster_rect: np.ndarray  # [N, 4] s0, s1, z0, z1 in metres along the wall

    def __len__(self) -> int:
        return len(self.p0)


@dataclass
class Scene:
    """Everything the ray caster and the trajectory need."""

    name: str
    walls: Walls
    box_lo: np.ndarray  # [B, 3]
    box_hi: np.ndarray  # [B, 3]
    ceiling: float | None  # height of a flat ceiling, or None under open sky
    floor_cell: float
    floor_material: np.ndarray  # [ny, nx] material per plan cell
    floor_tint: np.ndarray  # [ny, nx, 3]
    origin: np.ndarray  # world xy of plan cell (0, 0)
    path: np.ndarray  # [K, 2] polyline the camera walks
    doors: list[tuple[np.ndarray, np.ndarray]] = field(default_factory=list)  # (centre xy, direction into room)
    textures: np.ndarray | None = None
    posters: np.ndarray | None = None


class Plan:
    """A grid floor plan under construction."""

    def __init__(self, width_m: float, height_m: float, origin: np.ndarray, cell: float, wall_height: float):
        self.cell = cell
        self.origin = np.asarray(origin, dtype=np.float64)
        self.nx, self.ny = int(np.ceil(width_m / cell)), int(np.ceil(height_m / cell))
        self.free = np.zeros((self.ny, self.nx), bool)
        self.height = np.full((self.ny, self.nx), wall_height)
        self.region = np.full((self.ny, self.nx), -1)
        self.region_material: list[int] = []
        self.region_tint: list[np.ndarray] = []
        self.region_floor: list[int] = []

    def add_region(self, wall_material: int, floor_material: int, tint: np.ndarray) -> int:
        self.region_material.append(wall_material)
        self.region_floor.append(floor_material)
        self.region_tint.append(np.asarray(tint, dtype=np.float64))
        return len(self.region_material) - 1

    def cells(self, xmin: float, ymin: float, xmax: float, ymax: float) -> tuple[slice, slice]:
        # Rounding to the nearest cell boundary keeps a one-cell wall between rects one cell apart.
        i0 = int(np.round((ymin - self.origin[1]) / self.cell))
        i1 = int(np.round((ymax - self.origin[1]) / self.cell))
        j0 = int(np.round((xmin - self.origin[0]) / self.cell))
        j1 = int(np.round((xmax - self.origin[0]) / self.cell))
        return slice(max(i0, 0), min(i1, self.ny)), slice(max(j0, 0), min(j1, self.nx))

    def carve(self, rect: tuple[float, float, float, float], region: int) -> None:
        rows, cols = self.cells(*rect)
        self.free[rows, cols] = True
        self.region[rows, cols] = region

    def fill(self, rect: tuple[float, float, float, float], height: float | None = None) -> None:
        rows, cols = self.cells(*rect)
        self.free[rows, cols] = False
        if height is not None:
            self.height[rows, cols] = height

    def is_solid(self, rect: tuple[float, float, float, float]) -> bool:
        """Whether ``rect`` lies inside the plan and holds no free cell."""
        inside = rect[0] >= self.origin[0] and rect[1] >= self.origin[1]
        inside &= rect[2] <= self.origin[0] + self.nx * self.cell and rect[3] <= self.origin[1] + self.ny * self.cell
        rows, cols = self.cells(*rect)
        return bool(inside) and not self.free[rows, cols].any()

    def walls(self, rng: np.random.Generator, poster_count: int, poster_prob: float, patch_prob: float) -> Walls:
        """Boundaries between free and solid cells, merged into runs and cut into pieces of <= 3 m."""
        free = np.pad(self.free, 1)
        region = np.pad(self.region, 1, constant_values=-1)
        height = np.pad(self.height, 1, mode="edge")
        pieces: list[tuple] = []
        c, ox, oy = self.cell, self.origin[0] - self.cell, self.origin[1] - self.cell
        for axis in (0, 1):
            a, b = (free[:-1, :], free[1:, :]) if axis == 0 else (free[:, :-1], free[:, 1:])
            ra, rb = (region[:-1, :], region[1:, :]) if axis == 0 else (region[:, :-1], region[:, 1:])
            ha, hb = (height[:-1, :], height[1:, :]) if axis == 0 else (height[:, :-1], height[:, 1:])
            boundary = a != b
            # +1: free cell is at higher index (normal points to +axis); region/height of the free/solid side.
            side = np.where(b, 1, -1)
            reg = np.where(b, rb, ra)
            wall_h = np.where(b, ha, hb)
            lines = boundary.shape[0] if axis == 0 else boundary.shape[1]
            for line in range(lines):
                edge = boundary[line] if axis == 0 else boundary[:, line]
                keys = (
                    np.stack([side[line], reg[line], wall_h[line]], -1)
                    if axis == 0
                    else np.stack([side[:, line], reg[:, line], wall_h[:, line]], -1)
                )
                k = 0
                n = len(edge)
                while k < n:
                    if not edge[k]:
                        k += 1
                        continue
                    start = k
                    while k + 1 < n and edge[k + 1] and (keys[k + 1] == keys[start]).all():
                        k += 1
                    k += 1
                    s, r, h = keys[start]
                    pos = (line + 1) * c  # boundary coordinate along the fixed axis
                    a0, a1 = start * c, k * c  # run extent along the other axis
                    if axis == 0:
                        p0, p1 = np.array([ox + a0, oy + pos]), np.array([ox + a1, oy + pos])
                        normal = np.array([0.0, float(s)])
                    else:
                        p0, p1 = np.array([ox + pos, oy + a0]), np.array([ox + pos, oy + a1])
                        normal = np.array([float(s), 0.0])
                    pieces.append((p0, p1, float(h), normal, int(r)))
        return self._cut(pieces, rng, poster_count, poster_prob, patch_prob)

    def _cut(self, runs, rng, poster_count, poster_prob, patch_prob) -> Walls:
        cols: dict[str, list] = {
            k: [] for k in ("p0", "p1", "z1", "normal", "material", "tint", "u0", "poster", "rect")
        }
        for p0, p1, h, normal, reg in runs:
            length = float(np.linalg.norm(p1 - p0))
            count = max(1, int(np.ceil(length / MAX_PIECE_M)))
            run_offset = rng.uniform(0, 50)
            material = self.region_material[reg] if reg >= 0 else tx.CONCRETE
            tint = self.region_tint[reg] if reg >= 0 else np.ones(3)
            for k in range(count):
                q0 = p0 + (p1 - p0) * k / count
                q1 = p0 + (p1 - p0) * (k + 1) / count
                piece_len = length / count
                cols["p0"].append(q0)
                cols["p1"].append(q1)
                cols["z1"].append(h)
                cols["normal"].append(normal)
                patch = rng.random() < patch_prob
                cols["material"].append(tx.FLAT if patch else material)
                cols["tint"].append(tint * (rng.uniform(0.8, 1.1, 3) if patch else 1.0))
                cols["u0"].append(run_offset + piece_len * k)
                if poster_count and piece_len > 1.4 and rng.random() < poster_prob:
                    w, ph = rng.uniform(0.6, min(1.2, piece_len - 0.4)), rng.uniform(0.5, 1.0)
                    s0 = rng.uniform(0.2, piece_len - w - 0.2)
                    z0 = rng.uniform(1.0, max(1.05, min(h, 3.0) - ph - 0.2))
                    cols["poster"].append(int(rng.integers(poster_count)))
                    cols["rect"].append([s0, s0 + w, z0, z0 + ph])
                else:
                    cols["poster"].append(-1)
                    cols["rect"].append([0, 0, 0, 0])
        n = len(cols["p0"])
        return Walls(
            p0=np.array(cols["p0"]),
            p1=np.array(cols["p1"]),
            z0=np.zeros(n),
            z1=np.array(cols["z1"]),
            normal=np.array(cols["normal"]),
            material=np.array(cols["material"], dtype=np.int64),
            tint=np.array(cols["tint"]),
            u0=np.array(cols["u0"]),
            box=np.full(n, -1),
            poster=np.array(cols["poster"], dtype=np.int64),
            poster_rect=np.array(cols["rect"], dtype=np.float64),
        )


def _tint(rng: np.random.Generator, strength: float = 0.18) -> np.ndarray:
    """A colour multiplier: mostly a brightness change, with a slight shift of hue."""
    brightness = rng.uniform(1.0 - strength, 1.0 + strength / 2)
    return np.clip(brightness * (1.0 + rng.uniform(-0.06, 0.06, 3)), 0.6, 1.3)


def _box_faces(lo: np.ndarray, hi: np.ndarray, index: int, tint: np.ndarray, rng: np.random.Generator) -> list[tuple]:
    (x0, y0, _), (x1, y1, z1) = lo, hi
    corners = [
        ((x0, y0), (x1, y0), (0, -1)),
        ((x1, y0), (x1, y1), (1, 0)),
        ((x1, y1), (x0, y1), (0, 1)),
        ((x0, y1), (x0, y0), (-1, 0)),
    ]
    return [
        (np.array(a, float), np.array(b, float), z1, np.array(n, float), index, tint, rng.uniform(0, 20))
        for a, b, n in corners
    ]


def _distance_to_path(points: np.ndarray, path: np.ndarray) -> np.ndarray:
    best = np.full(len(points), np.inf)
    for a, b in zip(path[:-1], path[1:]):
        ab = b - a
        s = np.clip(((points - a) @ ab) / max(ab @ ab, 1e-12), 0, 1)
        best = np.minimum(best, np.linalg.norm(points - (a + s[:, None] * ab), axis=1))
    return best


def _place_boxes(
    plan: Plan, path: np.ndarray, rng: np.random.Generator, count: int, clearance: float
) -> tuple[np.ndarray, np.ndarray]:
    """Boxes on free floor, away from the path and from walls' corners, not overlapping each other."""
    free_cells = np.argwhere(plan.free)
    lo_list, hi_list = [], []
    for _ in range(count * 20):
        if len(lo_list) >= count:
            break
        i, j = free_cells[rng.integers(len(free_cells))]
        sx, sy, h = rng.uniform(0.35, 0.9), rng.uniform(0.35, 0.9), rng.uniform(0.35, 1.1)
        x0 = plan.origin[0] + j * plan.cell + rng.uniform(0, plan.cell)
        y0 = plan.origin[1] + i * plan.cell + rng.uniform(0, plan.cell)
        rect = (x0 - 0.05, y0 - 0.05, x0 + sx + 0.05, y0 + sy + 0.05)
        rows, cols = plan.cells(*rect)
        if not plan.free[rows, cols].all():
            continue
        corners = np.array([[x0, y0], [x0 + sx, y0], [x0, y0 + sy], [x0 + sx, y0 + sy], [x0 + sx / 2, y0 + sy / 2]])
        if _distance_to_path(corners, path).min() < clearance:
            continue
        if any(
            x0 < hi[0] + 0.1 and lo[0] < x0 + sx + 0.1 and y0 < hi[1] + 0.1 and lo[1] < y0 + sy + 0.1
            for lo, hi in zip(lo_list, hi_list)
        ):
            continue
        lo_list.append(np.array([x0, y0, 0.0]))
        hi_list.append(np.array([x0 + sx, y0 + sy, h]))
    return np.array(lo_list).reshape(-1, 3), np.array(hi_list).reshape(-1, 3)


def _with_box_faces(
    walls: Walls, box_lo: np.ndarray, box_hi: np.ndarray, material: int, first_index: int, rng: np.random.Generator
) -> Walls:
    """``walls`` with the four faces of each box appended (box indices from ``first_index``)."""
    faces = [
        f
        for b, (lo, hi) in enumerate(zip(box_lo, box_hi))
        for f in _box_faces(lo, hi, first_index + b, _tint(rng, 0.25), rng)
    ]
    if not faces:
        return walls
    m = len(faces)
    return Walls(
        p0=np.concatenate([walls.p0, [f[0] for f in faces]]),
        p1=np.concatenate([walls.p1, [f[1] for f in faces]]),
        z0=np.concatenate([walls.z0, np.zeros(m)]),
        z1=np.concatenate([walls.z1, [f[2] for f in faces]]),
        normal=np.concatenate([walls.normal, [f[3] for f in faces]]),
        material=np.concatenate([walls.material, np.full(m, material)]),
        tint=np.concatenate([walls.tint, [f[5] for f in faces]]),
        u0=np.concatenate([walls.u0, [f[6] for f in faces]]),
        box=np.concatenate([walls.box, [f[4] for f in faces]]),
        poster=np.concatenate([walls.poster, np.full(m, -1)]),
        poster_rect=np.concatenate([walls.poster_rect, np.zeros((m, 4))]),
    )


def with_object(
    scene: Scene, centre: np.ndarray, size: float, height: float, clear_radius: float, rng: np.random.Generator
) -> Scene:
    """The scene with a brick-textured box of ``size`` x ``size`` x ``height`` metres standing at ``centre``
    (xy), and no other box within ``clear_radius`` of it: something for an orbit to circle, in plain view."""
    middle = (scene.box_lo[:, :2] + scene.box_hi[:, :2]) / 2
    kept = np.linalg.norm(middle - centre, axis=1) > clear_radius
    renumber = np.full(len(kept) + 1, -1)  # index -1 (plan walls) stays -1
    renumber[:-1][kept] = np.arange(int(kept.sum()))
    faces = (scene.walls.box < 0) | kept[np.maximum(scene.walls.box, 0)]
    walls = Walls(**{name: getattr(scene.walls, name)[faces] for name in Walls.__dataclass_fields__})
    walls.box = renumber[walls.box]
    lo = np.array([[centre[0] - size / 2, centre[1] - size / 2, 0.0]])
    hi = np.array([[centre[0] + size / 2, centre[1] + size / 2, height]])
    walls = _with_box_faces(walls, lo, hi, tx.BRICK, int(kept.sum()), rng)
    return replace(
        scene,
        walls=walls,
        box_lo=np.concatenate([scene.box_lo[kept], lo]),
        box_hi=np.concatenate([scene.box_hi[kept], hi]),
    )


def wall_clearance(scene: Scene, points: np.ndarray, min_height: float = 1.2) -> np.ndarray:
    """Horizontal distance (metres) from each point ``[M, 2]`` to the nearest wall taller than ``min_height``."""
    tall = scene.walls.z1 > min_height
    best = np.full(len(points), np.inf)
    for a, b in zip(scene.walls.p0[tall], scene.walls.p1[tall]):
        best = np.minimum(best, _distance_to_path(points, np.stack([a, b])))
    return best


def _finish(
    name: str,
    plan: Plan,
    path: np.ndarray,
    rng: np.random.Generator,
    *,
    ceiling: float | None,
    n_boxes: int,
    clearance: float,
    doors,
    poster_prob: float,
) -> Scene:
    textures = tx.make_textures(rng)
    posters = tx.make_posters(rng)
    walls = plan.walls(rng, len(posters), poster_prob, patch_prob=0.12)
    box_lo, box_hi = _place_boxes(plan, path, rng, n_boxes, clearance)
    walls = _with_box_faces(walls, box_lo, box_hi, tx.CARDBOARD, 0, rng)
    # Solid cells have region -1, which picks the appended last entry.
    floor_material = np.array(plan.region_floor + [tx.CONCRETE])[plan.region]
    floor_tint = np.concatenate([np.array(plan.region_tint).reshape(-1, 3), np.ones((1, 3))])[plan.region]
    return Scene(
        name,
        walls,
        box_lo,
        box_hi,
        ceiling,
        plan.cell,
        floor_material,
        floor_tint,
        plan.origin,
        path,
        doors,
        textures,
        posters,
    )


def _turning_path(rng: np.random.Generator, total: float, section_range: tuple[float, float]) -> np.ndarray:
    """An axis-aligned polyline of straight sections with 90 degree turns, never crossing itself."""
    for _ in range(200):
        points, heading, length = [np.zeros(2)], 0, 0.0
        while length < total:
            section = min(rng.uniform(*section_range), total - length + 2.0)
            step = np.array([np.cos(heading * np.pi / 2), np.sin(heading * np.pi / 2)]).round()
            points.append(points[-1] + step * section)
            length += section
            heading = (heading + (1 if rng.random() < 0.5 else -1)) % 4
        pts = np.array(points)
        if _self_clear(pts, 12.0):
            return pts
    raise RuntimeError("could not lay out a non-crossing path")


def _self_clear(pts: np.ndarray, margin: float) -> bool:
    """Whether non-adjacent sections of the polyline stay ``margin`` metres apart."""
    for i in range(len(pts) - 1):
        dense = pts[i] + np.linspace(0, 1, 20)[:, None] * (pts[i + 1] - pts[i])
        others = [k for k in range(len(pts) - 1) if abs(k - i) > 1]
        for k in others:
            if _distance_to_path(dense, pts[k : k + 2]).min() < margin:
                return False
    return True


def corridor(rng: np.random.Generator, length: float = 120.0) -> Scene:
    """A long corridor with turns, side rooms behind doors, pillars and boxes."""
    width, wall_h, cell = 2.5, 3.0, 0.25
    path = _turning_path(rng, length, (18.0, 34.0))
    lo, hi = path.min(0) - 12, path.max(0) + 12
    plan = Plan(*(hi - lo), origin=lo, cell=cell, wall_height=wall_h)
    half = width / 2
    wall_materials = (tx.PLASTER, tx.BRICK, tx.PLASTER, tx.FLAT, tx.CONCRETE)
    for k, (a, b) in enumerate(zip(path[:-1], path[1:])):
        region = plan.add_region(wall_materials[k % len(wall_materials)], tx.TILES, _tint(rng))
        rect = (min(a[0], b[0]) - half, min(a[1], b[1]) - half, max(a[0], b[0]) + half, max(a[1], b[1]) + half)
        plan.carve(rect, region)
    doors = []
    for a, b in zip(path[:-1], path[1:]):
        direction = (b - a) / np.linalg.norm(b - a)
        normal = np.array([-direction[1], direction[0]])
        sec_len = float(np.linalg.norm(b - a))
        # Pillars every 5 m against alternating walls, away from the corners.
        for k, s in enumerate(np.arange(3.0, sec_len - 3.0, 5.0)):
            side = 1 if k % 2 == 0 else -1
            centre = a + direction * s + normal * side * (half - 0.25)
            plan.fill((centre[0] - 0.25, centre[1] - 0.25, centre[0] + 0.25, centre[1] + 0.25))
        # Side rooms between pillars, each behind a 0.25 m wall with a door.
        for s in np.arange(5.0, sec_len - 6.0, rng.uniform(7.0, 10.0)):
            side = rng.choice([-1, 1])
            room_w, room_d, door_w = rng.uniform(4, 6.5), rng.uniform(3.5, 6), rng.uniform(1.0, 1.5)
            near = a + direction * (s + 0.5) + normal * side * (half + 0.25)
            far = near + direction * room_w + normal * side * room_d
            rect = (min(near[0], far[0]), min(near[1], far[1]), max(near[0], far[0]), max(near[1], far[1]))
            # The room, its walls and 0.5 m around it must still be solid (the corridor side only up to its wall).
            q0 = near - direction * 0.5 + normal * side * 0.1
            q1 = far + direction * 0.5 + normal * side * 0.5
            if not plan.is_solid((min(q0[0], q1[0]), min(q0[1], q1[1]), max(q0[0], q1[0]), max(q0[1], q1[1]))):
                continue
            region = plan.add_region(
                int(rng.choice([tx.PLASTER, tx.WOOD, tx.BRICK, tx.FLAT])),
                int(rng.choice([tx.WOOD, tx.TILES, tx.CONCRETE])),
                _tint(rng, 0.3),
            )
            plan.carve(rect, region)
            door_c = a + direction * (s + 0.5 + room_w / 2) + normal * side * (half + 0.125)
            d0 = door_c - direction * door_w / 2 - normal * 0.2
            d1 = door_c + direction * door_w / 2 + normal * 0.2
            plan.carve((min(d0[0], d1[0]), min(d0[1], d1[1]), max(d0[0], d1[0]), max(d0[1], d1[1])), region)
            doors.append((door_c, normal * side))
    return _finish(
        "corridor",
        plan,
        path,
        rng,
        ceiling=wall_h,
        n_boxes=int(length / 3),
        clearance=0.9,
        doors=doors,
        poster_prob=0.3,
    )


def rooms(rng: np.random.Generator, length: float = 120.0) -> Scene:
    """A grid of rooms joined by doors; the camera snakes through them room after room."""
    size, wall, wall_h, cell = 6.0, 0.25, 2.8, 0.25
    n_rooms = max(4, int(np.ceil(length / size)) + 1)
    cols = int(np.ceil(np.sqrt(n_rooms)))
    rows = int(np.ceil(n_rooms / cols))
    pitch = size + wall
    plan = Plan(cols * pitch + 2, rows * pitch + 2, origin=np.array([-1.0, -1.0]), cell=cell, wall_height=wall_h)
    centres, order = {}, []
    for r in range(rows):
        for c in range(cols):
            x0, y0 = c * pitch, r * pitch
            region = plan.add_region(
                int(rng.choice([tx.PLASTER, tx.BRICK, tx.WOOD, tx.FLAT])),
                int(rng.choice([tx.WOOD, tx.TILES, tx.CONCRETE])),
                _tint(rng, 0.3),
            )
            plan.carve((x0, y0, x0 + size, y0 + size), region)
            centres[(r, c)] = (np.array([x0 + size / 2, y0 + size / 2]), region)
    for r in range(rows):
        order += [(r, c) for c in (range(cols) if r % 2 == 0 else reversed(range(cols)))]
    order = order[:n_rooms]
    path, doors = [centres[order[0]][0]], []
    for prev, nxt in zip(order[:-1], order[1:]):
        a, region = centres[prev]
        b = centres[nxt][0]
        door_c = (a + b) / 2
        direction = (b - a) / np.linalg.norm(b - a)
        across = np.array([-direction[1], direction[0]])
        d0, d1 = door_c - across * 0.6 - direction * 0.3, door_c + across * 0.6 + direction * 0.3
        plan.carve((min(d0[0], d1[0]), min(d0[1], d1[1]), max(d0[0], d1[0]), max(d0[1], d1[1])), region)
        path += [door_c, b]
        doors.append((door_c, direction))
    return _finish(
        "rooms",
        plan,
        np.array(path),
        rng,
        ceiling=wall_h,
        n_boxes=int(n_rooms * 2.5),
        clearance=1.0,
        doors=[],
        poster_prob=0.35,
    )


def outdoor(rng: np.random.Generator, length: float = 150.0) -> Scene:
    """Streets between city blocks of buildings of varied height, under open sky."""
    street, cell = 10.0, 0.5
    path = _turning_path(rng, length, (25.0, 45.0))
    lo, hi = path.min(0) - 30, path.max(0) + 30
    plan = Plan(*(hi - lo), origin=lo, cell=cell, wall_height=12.0)
    # Buildings: 8-20 m lots with their own heights; streets carved afterwards.
    y = lo[1]
    while y < hi[1]:
        depth = rng.uniform(8, 20)
        x = lo[0]
        while x < hi[0]:
            width = rng.uniform(8, 20)
            plan.fill((x, y, x + width, y + depth), height=rng.uniform(6, 25))
            x += width
        y += depth
    region_materials = (tx.FACADE, tx.CONCRETE, tx.BRICK, tx.FACADE)
    half = street / 2
    for k, (a, b) in enumerate(zip(path[:-1], path[1:])):
        region = plan.add_region(region_materials[k % len(region_materials)], tx.ASPHALT, _tint(rng, 0.2))
        rect = (min(a[0], b[0]) - half, min(a[1], b[1]) - half, max(a[0], b[0]) + half, max(a[1], b[1]) + half)
        plan.carve(rect, region)
    return _finish(
        "outdoor", plan, path, rng, ceiling=None, n_boxes=int(length / 4), clearance=2.0, doors=[], poster_prob=0.15
    )


def build_scene(name: str, rng: np.random.Generator, length: float | None = None) -> Scene:
    """Build scene ``name`` (one of :data:`SCENES`) of at least ``length`` metres of path."""
    builders = {"corridor": corridor, "rooms": rooms, "outdoor": outdoor}
    if name not in builders:
        raise ValueError(f"unknown scene {name!r}; choose one of {', '.join(SCENES)}")
    return builders[name](rng) if length is None else builders[name](rng, length)
