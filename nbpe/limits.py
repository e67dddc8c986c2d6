"""The ranges of user input that nbpe accepts, and the error raised for input outside them.

Imports only the standard library: the command line checks its arguments against these ranges
before it imports JAX or MuJoCo. Scene files are checked against the same ranges
(``nbpe.scene``), and a scene's physical plausibility (``nbpe.preflight``) before any run.

Every error a user can fix (a bad argument, file or scene) is an :class:`InputError`; its
message is one line that names the input and the fix. The command line prints it and exits
with status 2. Any other exception is a bug.
"""

from __future__ import annotations

SEED_MAX = 2**32 - 1
"""Largest seed. JAX's PRNG (``jax.random.key``, 64-bit mode off) keeps a seed's low 32 bits,
so seed ``2**32 + s`` would silently repeat seed ``s``; larger Python ints overflow it."""

GRID_CELL_RANGE = (1e-3, 0.05)
"""Accepted occupancy cell edge (m): the hand's smallest spheres are 8 mm in radius, and a
cell below 1 mm only multiplies the memory (a cell above 5 cm is larger than the objects)."""

MAX_CELLS_PER_AXIS = 1024
"""Most grid cells along one axis."""

MAX_GRID_CELLS = 2**24
"""Most grid cells in all (256^3; the default grid has 144,000): JAX indexes with int32, and
index arithmetic over a grid of 2 * 10^8 cells overflows it."""

MAX_IMAGE_SIDE = 16384
"""Largest camera ``width`` or ``height`` (px, full resolution)."""

OBJECT_RADIUS_RANGE = (0.01, 0.3)
"""Accepted radius (m) of the sphere enclosing an object (``nbpe.objects.object_extent``):
from 2 to 60 cm across, what the SoftHand (a palm about 10 cm wide) can touch and a grid box
of tens of centimetres holds. The built-in objects are 7-14 cm."""

MAX_MESH_FACES = 200_000
"""Most triangles of a user mesh. A non-convex mesh is decomposed into convex parts by CoACD,
whose time grows with the triangles (on 2 loaded cores: 18 s for 1,000, 4 minutes for
40,000); decimate larger meshes first."""

SLOW_MESH_FACES = 5_000
"""Above this many triangles a non-convex mesh's decomposition is announced (a warning), so a
long load is not mistaken for a hang."""

TABLE_TOLERANCE = 0.002
"""How far (m) an object's lowest point may lie below or above the table's top (z = 0) and
still count as resting on it."""

EPISODE_SIZES: dict[str, tuple[int, int]] = {
    "hypotheses": (1, 1_000_000),
    "points": (1, 100_000),
    "candidates": (1, 1_000_000),
    "waypoints": (2, 10_000),
    "max-actions": (1, 10_000),
}
"""Accepted range of each episode size, by command-line flag (inclusive). ``waypoints`` needs
two (an action's start and end); the memory check (``nbpe.preflight``) bounds the products."""


class InputError(ValueError):
    """A user input (argument, file, scene) that cannot be used; the message is one line that
    names the input and the fix."""
