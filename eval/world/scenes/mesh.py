"""Scenes as labelled triangle meshes (trimesh), and back.

``scene_to_mesh`` turns a ``Scene``'s vector description into a ``trimesh.Scene`` with one node per
part, named ``kind/...``:

- ``floor/room_<id>/<room_type>``: the room's floor polygon, a flat surface at z = 0 facing up.
- ``wall/<k>``: wall ``k`` (index into ``scene.walls``) as boxes from the floor to its height,
  ``thickness`` wide, reaching half a thickness past each end (so corners close), split around
  every door opening on its line.
- ``door_lintel/<d>/wall_<k>``: door ``d``'s lintel in wall ``k``, a box over the opening from the
  door's height to the wall's; a door as tall as its wall or taller gets a flat one at its height.
- ``object/<instance>/<category>``: object ``instance - 1`` as its upright box.

The frame is the Scene's: z up, metres (not glTF's y up: a glTF viewer shows the house on its
side). Vertex order carries what a box's shape cannot: a node's first two vertices run along its
x axis (a wall's and a door's a->b direction, an object's +x), and a floor's vertices are its
polygon in order. GLB stores float32 positions; ``scene_from_mesh`` reads each as the shortest
decimal that rounds to it, so a Scene whose coordinates have up to 7 significant digits comes back
exactly, and any other within float32 precision with the same float32 rasters. Attributes that are
not geometry ride in each mesh's ``metadata`` (glTF ``extras``): a door's ``rooms``, an object's
``room``, ``parent`` and ``source``; meshes without them get the Scene defaults.

Not represented: a door on no wall (it cuts nothing in the rasters either). A full-height opening
at a wall's end shortens the rebuilt wall.

Legend: ``K`` polygon vertices, ``V`` vertices, ``F`` faces.
"""

from __future__ import annotations

import re
from collections import defaultdict
from pathlib import Path

import numpy as np
import trimesh

from ._scene import Door, Room, Scene, SceneObject, Wall, _collinear
from .vocabulary import CATEGORIES, DOOR, FLOOR, WALL, category_id, palette

__all__ = ["scene_to_mesh", "scene_from_mesh", "export_glb", "node_category", "triangulate"]


# fmt: off
# two triangles per face, outward: bottom (0-3), top (4-7), then the four sides
_BOX_FACES = np.array([
    [0, 2, 1], [0, 3, 2], [4, 5, 6], [4, 6, 7],
    [0, 1, 5], [0, 5, 4], [1, 2, 6], [1, 6, 5], [2, 3, 7], [2, 7, 6], [3, 0, 4], [3, 4, 7],
])
# fmt: on

_NAME = re.compile(
    r"^(?:floor/room_(?P<room>-?\d+)/(?P<room_type>.+)"
    r"|wall/(?P<wall>\d+)"
    r"|door_lintel/(?P<door>\d+)/wall_(?P<door_wall>\d+)"
    r"|object/(?P<instance>\d+)/(?P<category>[^/]+))$"
)


# ---------------------------------------------------------------------------------- building


def _segment_box(p, q, thickness: float, z0: float, z1: float) -> np.ndarray:
    """float[8, 3] corners of the box on the centre line ``p``-``q``: bottom (p-side right, q-side
    right, q-side left, p-side left), then top in the same order. Right is looking from p to q."""
    p, q = np.asarray(p, float), np.asarray(q, float)
    u = (q - p) / max(float(np.hypot(*(q - p))), 1e-12)
    off = 0.5 * thickness * np.array([-u[1], u[0]])
    ring = np.stack([p - off, q - off, q + off, p + off])
    return np.concatenate([np.c_[ring, np.full(4, z0)], np.c_[ring, np.full(4, z1)]])


def _boxes_mesh(boxes: list[np.ndarray], category: int, metadata: dict | None = None):
    """One mesh of several ``_segment_box`` boxes, coloured by ``category``."""
    verts = np.concatenate(boxes)
    faces = np.concatenate([_BOX_FACES + 8 * k for k in range(len(boxes))])
    return _mesh(verts, faces, category, metadata)


def _mesh(verts, faces, category: int, metadata: dict | None = None) -> trimesh.Trimesh:
    mesh = trimesh.Trimesh(verts, faces, process=False, metadata=dict(metadata or {}))
    rgba = np.append(palette()[category], 255).astype(np.uint8)
    mesh.visual = trimesh.visual.ColorVisuals(mesh, face_colors=np.tile(rgba, (len(faces), 1)))
    return mesh


def _signed_area(poly: np.ndarray) -> float:
    x, y = poly[:, 0], poly[:, 1]
    return 0.5 * float(np.sum(x * np.roll(y, -1) - np.roll(x, -1) * y))


def _cross(o, a, b) -> float:
    return float((a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0]))


def triangulate(poly) -> np.ndarray:
    """Ear-clipping triangulation of a simple polygon float[K, 2] (either orientation; collinear
    vertices allowed). Returns int[K - 2, 3] vertex indices, counter-clockwise seen from above.

    Raises:
      ValueError: the polygon is not simple (no ear can be cut).
    """
    poly = np.asarray(poly, float)
    order = list(range(len(poly)))
    if _signed_area(poly) < 0:
        order.reverse()
    eps = 1e-12 * max(1.0, float(np.ptp(poly, axis=0).max()) ** 2)
    tris = []
    while len(order) > 3:
        for k in range(len(order)):
            a, b, c = order[k - 1], order[k], order[(k + 1) % len(order)]
            if _cross(poly[a], poly[b], poly[c]) < -eps:
                continue  # reflex
            others = [m for m in order if m not in (a, b, c)]
            if any(_cross(poly[a], poly[b], poly[m]) > eps and _cross(poly[b], poly[c], poly[m]) > eps
                   and _cross(poly[c], poly[a], poly[m]) > eps for m in others):
                continue  # another vertex inside the ear
            tris.append((a, b, c))
            del order[k]
            break
        else:
            raise ValueError(f"polygon is not simple: {poly.tolist()}")
    tris.append(tuple(order))
    return np.array(tris, np.int64)


def _door_interval(wall: Wall, door: Door) -> tuple[float, float] | None:
    """The door's opening as an interval of distance along ``wall`` from ``wall.a``, clipped to the
    wall's extent (half a thickness past each end); None if the door is not on the wall."""
    if not _collinear(wall.a, wall.b, door.a, door.b):
        return None
    a = np.asarray(wall.a, float)
    d = np.asarray(wall.b, float) - a
    length = float(np.hypot(*d))
    u = d / max(length, 1e-12)
    s = sorted(float((np.asarray(p, float) - a) @ u) for p in (door.a, door.b))
    lo, hi = max(s[0], -0.5 * wall.thickness), min(s[1], length + 0.5 * wall.thickness)
    return (lo, hi) if hi - lo > 1e-9 else None


def _wall_nodes(k: int, wall: Wall, doors) -> dict[str, trimesh.Trimesh]:
    """``wall/<k>`` (its pieces between openings) and the lintels of the doors on it."""
    a = np.asarray(wall.a, float)
    d = np.asarray(wall.b, float) - a
    length = float(np.hypot(*d))
    u = d / max(length, 1e-12)
    at = lambda s: a + s * u  # noqa: E731
    half = 0.5 * wall.thickness
    openings = [(i, iv) for i, door in enumerate(doors) if (iv := _door_interval(wall, door))]
    nodes = {}
    pieces, start = [], -half
    for lo, hi in sorted(iv for _, iv in openings):
        if lo > start + 1e-9:
            pieces.append(_segment_box(at(start), at(lo), wall.thickness, 0.0, wall.height))
        start = max(start, hi)
    if length + half > start + 1e-9:
        pieces.append(_segment_box(at(start), at(length + half), wall.thickness, 0.0, wall.height))
    if pieces:
        nodes[f"wall/{k}"] = _boxes_mesh(pieces, WALL)
    for i, (lo, hi) in openings:
        door = doors[i]
        p, q = at(lo), at(hi)
        if (np.asarray(door.b, float) - np.asarray(door.a, float)) @ u < 0:
            p, q = q, p  # the lintel runs along the door's own a -> b
        box = _segment_box(p, q, wall.thickness, door.height, max(door.height, wall.height))
        nodes[f"door_lintel/{i}/wall_{k}"] = _boxes_mesh([box], DOOR, {"rooms": list(door.rooms)})
    return nodes


def scene_to_mesh(scene: Scene) -> trimesh.Scene:
    """The scene's vector description as a labelled ``trimesh.Scene`` (names in the module doc)."""
    nodes: dict[str, trimesh.Trimesh] = {}
    for room in scene.rooms:
        if len(room.polygon) < 3:
            continue
        verts = np.c_[room.polygon, np.zeros(len(room.polygon))]
        nodes[f"floor/room_{room.id}/{room.room_type}"] = _mesh(verts, triangulate(room.polygon), FLOOR)
    for k, wall in enumerate(scene.walls):
        nodes.update(_wall_nodes(k, wall, scene.doors))
    for k, obj in enumerate(scene.objects):
        c, (sx, sy, _), (lo, hi) = np.asarray(obj.center[:2], float), obj.size, obj.z_range
        ux = np.array([np.cos(obj.yaw), np.sin(obj.yaw)])
        box = _segment_box(c - 0.5 * sx * ux, c + 0.5 * sx * ux, sy, lo, hi)
        meta = {"room": obj.room, "parent": obj.parent, "source": obj.source}
        nodes[f"object/{k + 1}/{obj.category}"] = _boxes_mesh([box], category_id(obj.category), meta)
    out = trimesh.Scene()
    for name, mesh in nodes.items():
        out.add_geometry(mesh, node_name=name, geom_name=name)
    return out


def export_glb(scene: Scene, path) -> Path:
    """Write ``scene_to_mesh(scene)`` as a binary glTF to ``path``; returns the path."""
    path = Path(path)
    scene_to_mesh(scene).export(str(path), file_type="glb")
    return path


def node_category(name: str) -> int:
    """The category id a node of a labelled mesh shows: floor, wall, door (a lintel) or the
    object's category.

    Raises:
      ValueError: the name does not follow the module's naming scheme.
    """
    m = _NAME.match(name)
    if m is None:
        raise ValueError(f"node {name!r} is not floor/room_<id>/<type>, wall/<k>, "
                         "door_lintel/<d>/wall_<k> or object/<instance>/<category>")
    if m["room"] is not None:
        return FLOOR
    if m["wall"] is not None:
        return WALL
    if m["door"] is not None:
        return DOOR
    if m["category"] not in CATEGORIES:
        raise ValueError(f"node {name!r}: unknown category {m['category']!r}")
    return category_id(m["category"])


# ---------------------------------------------------------------------------------- reading


def _polygon(verts: np.ndarray, faces: np.ndarray) -> np.ndarray:
    """float[K, 2]: the outline of a triangulated floor: its boundary edges chained into one loop,
    from the lowest-numbered vertex towards its lower-numbered neighbour."""
    _, first, index = np.unique(verts[:, :2], axis=0, return_index=True, return_inverse=True)
    rank = np.argsort(np.argsort(first))  # one id per position, in the order positions first appear
    faces = rank[index.reshape(-1)][faces]
    edges = np.sort(np.concatenate([faces[:, [0, 1]], faces[:, [1, 2]], faces[:, [2, 0]]]), axis=1)
    edges = edges[edges[:, 0] != edges[:, 1]]
    uniq, count = np.unique(edges, axis=0, return_counts=True)
    neighbours = defaultdict(list)
    for a, b in uniq[count == 1]:
        neighbours[a].append(b)
        neighbours[b].append(a)
    if not neighbours or any(len(n) != 2 for n in neighbours.values()):
        raise ValueError("its boundary is not one simple loop")
    start = min(neighbours)
    loop, prev, cur = [start], start, min(neighbours[start])
    while cur != start and len(loop) <= len(neighbours):
        loop.append(cur)
        a, b = neighbours[cur]
        prev, cur = cur, (b if a == prev else a)
    if len(loop) != len(neighbours):
        raise ValueError("its boundary is not one simple loop")
    return verts[np.sort(first)][loop, :2]


def _box_frame(verts: np.ndarray):
    """The oriented box around ``verts`` float[V, 3] whose x axis is the first edge's direction.

    Returns:
      (u, n, along, across, z): unit x axis f64[2] and its left normal, and the (min, max) of the
      vertices along u, along n and in z.
    """
    d = verts[1, :2] - verts[0, :2]
    u = d / max(float(np.hypot(*d)), 1e-12)
    n = np.array([-u[1], u[0]])
    proj = lambda a: (float(a.min()), float(a.max()))  # noqa: E731
    return u, n, proj(verts[:, :2] @ u), proj(verts[:, :2] @ n), proj(verts[:, 2])


def _shortest(a) -> np.ndarray:
    """f64[...]: each value's float32 as the shortest decimal that rounds back to it."""
    return np.asarray(a, np.float32).astype(str).astype(np.float64) + 0.0  # + 0.0: no -0.0


def _pt(p) -> tuple[float, float]:
    # derived horizontal values snap back to short decimals too (their cell-centre tests may tie
    # exactly); heights are left as computed, so lo and hi rebuild to the same float32
    x, y = _shortest(p)
    return (float(x), float(y))


def _read_nodes(mesh_or_path) -> tuple[str, list[tuple[str, trimesh.Trimesh]]]:
    """(source label, [(node name, mesh in world coordinates)]) of a labelled mesh or GLB path."""
    if isinstance(mesh_or_path, (str, Path)):
        source = str(mesh_or_path)
        loaded = trimesh.load(source, force="scene")
    elif isinstance(mesh_or_path, trimesh.Scene):
        source, loaded = "<trimesh.Scene>", mesh_or_path
    else:
        raise TypeError("scene_from_mesh takes a trimesh.Scene or a path, not "
                        f"{type(mesh_or_path).__name__}")
    nodes = []
    for node in loaded.graph.nodes_geometry:
        transform, geom = loaded.graph[node]
        mesh = loaded.geometry[geom]
        verts = _shortest(trimesh.transform_points(np.asarray(mesh.vertices, float), transform))
        nodes.append((node, trimesh.Trimesh(verts, mesh.faces, process=False, metadata=mesh.metadata)))
    return source, nodes


def scene_from_mesh(mesh_or_path, *, name: str, cell_size: float = 0.05, **build) -> Scene:
    """Rebuild a Scene from a labelled mesh (``scene_to_mesh``'s, or a GLB file of one).

    Args:
      mesh_or_path: a ``trimesh.Scene`` in the Scene frame (z up), or a path trimesh loads.
      name: the scene id.
      cell_size: raster cell size for ``Scene.build``.
      **build: further ``Scene.build`` arguments (``grid``, ``agent_radius``, ``max_bands``, ...).

    Rooms come out sorted by id, walls, doors and objects by their number in the node names
    (objects are renumbered 1..M in that order).

    Raises:
      ValueError: a node name outside the naming scheme, an unknown category, a floor that is not
        one simple loop, or no floor; the message names the node and the file.
    """
    source, nodes = _read_nodes(mesh_or_path)
    rooms, objects = [], []
    walls, lintels = defaultdict(lambda: ([], [])), defaultdict(list)
    for node, mesh in nodes:
        m = _NAME.match(node)
        if m is None:
            raise ValueError(f"{source}: node {node!r}: not floor/room_<id>/<type>, wall/<k>, "
                             "door_lintel/<d>/wall_<k> or object/<instance>/<category>")
        if m["room"] is not None:
            try:
                polygon = _polygon(np.asarray(mesh.vertices), np.asarray(mesh.faces))
            except ValueError as err:
                raise ValueError(f"{source}: node {node!r}: {err}") from None
            rooms.append(Room(int(m["room"]), m["room_type"], polygon))
        elif m["wall"] is not None:
            walls[int(m["wall"])][0].append(mesh)
        elif m["door"] is not None:
            lintels[int(m["door"])].append(mesh)
            walls[int(m["door_wall"])][1].append(mesh)
        else:
            if m["category"] not in CATEGORIES:
                raise ValueError(f"{source}: node {node!r}: unknown category {m['category']!r} "
                                 "(eval.world.scenes.vocabulary.CATEGORIES)")
            objects.append((int(m["instance"]), m["category"], mesh))
    if not rooms:
        raise ValueError(f"{source}: no floor/room_<id>/<type> node")

    return Scene.build(
        name,
        sorted(rooms, key=lambda r: r.id),
        [_wall(*parts) for _, parts in sorted(walls.items())],
        [_door(parts) for _, parts in sorted(lintels.items())],
        [_object(category, mesh) for _, category, mesh in sorted(objects, key=lambda o: o[0])],
        cell_size=cell_size,
        **build,
    )


def _wall(pieces: list[trimesh.Trimesh], lintels: list[trimesh.Trimesh]) -> Wall:
    """A wall from its pieces and the lintels in it (a wall all door has no pieces)."""
    parts = pieces + lintels
    verts = np.concatenate([np.asarray(p.vertices) for p in parts])
    u, n, (a0, a1), (c0, c1), _ = _box_frame(verts)
    thickness = c1 - c0
    centre = 0.5 * (c0 + c1) * n
    height = float(np.asarray(parts[0].vertices)[:, 2].max())
    return Wall(_pt((a0 + 0.5 * thickness) * u + centre), _pt((a1 - 0.5 * thickness) * u + centre),
                float(_shortest(thickness)), height)


def _door(parts: list[trimesh.Trimesh]) -> Door:
    """A door from its lintels (one per wall it opens)."""
    verts = np.concatenate([np.asarray(p.vertices) for p in parts])
    u, n, (a0, a1), (c0, c1), (z0, _) = _box_frame(verts)
    centre = 0.5 * (c0 + c1) * n
    rooms = tuple(int(r) for r in parts[0].metadata.get("rooms", (-1, -1)))
    return Door(_pt(a0 * u + centre), _pt(a1 * u + centre), z0, rooms)


def _object(category: str, mesh: trimesh.Trimesh) -> SceneObject:
    """An object from its box (or any mesh: its box along the first edge)."""
    verts = np.asarray(mesh.vertices)
    u, n, (a0, a1), (c0, c1), (z0, z1) = _box_frame(verts)
    centre = 0.5 * (a0 + a1) * u + 0.5 * (c0 + c1) * n
    meta = mesh.metadata
    return SceneObject(
        category, (*_pt(centre), 0.5 * (z0 + z1)), (*_pt((a1 - a0, c1 - c0)), z1 - z0),
        yaw=float(np.arctan2(u[1], u[0])), room=int(meta.get("room", -1)),
        parent=int(meta.get("parent", 0)), source=str(meta.get("source", "")),
    )
