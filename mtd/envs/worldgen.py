"""Crafter's world generation, compiled: the same worlds as ``crafter.worldgen``, about 12x
faster.

``crafter.worldgen.generate_world`` visits the 64 x 64 cells in Python, ~12 us each (about
52 ms per reset on the development machine, even with opensimplex's numba noise; 4.3 ms here,
``python -m mtd.bench env``), about a quarter of an env actor's time under a random policy
(episodes last ~180 steps of ~1 ms). :func:`generate_world` does the same in three parts:

1. the five noise fields every cell needs (start area, water, mountain), evaluated with
   opensimplex's own compiled ``_noise3`` and combined with NumPy in the order of operations
   crafter uses (so every float is the same);
2. one compiled pass over the cells in crafter's order (x-major) that takes the same
   branches, evaluates the other noise fields only where crafter does, and consumes uniforms
   in the same sequence from a buffer drawn from the world's ``RandomState``;
3. the same for the creatures, which are then added in crafter's order.

The world's ``RandomState`` ends in exactly the state crafter's generator leaves it in (the
buffer is drawn, the state restored, and exactly the uniforms used are drawn again), so the
rest of the episode is unchanged too. ``tests/test_env.py`` compares the material map, the
objects and the random state with crafter's generator on many seeds.

:func:`install` makes a ``crafter.Env`` use it; without numba, or with an opensimplex whose
internals differ, it leaves crafter's generator in place (:data:`AVAILABLE` says which).
"""

from __future__ import annotations

import numpy as np

__all__ = ["AVAILABLE", "generate_world", "install"]

try:
    from numba import config as _numba_config
    from numba import njit
    from opensimplex import OpenSimplex
    from opensimplex.internals import _noise3

    _probe = OpenSimplex(seed=1)
    AVAILABLE = (hasattr(_probe, "_perm") and hasattr(_probe, "_perm_grad_index3")
                 and not _numba_config.DISABLE_JIT)  # uncompiled it would be slower
except ImportError:  # no numba (opensimplex then runs in Python): keep crafter's generator
    AVAILABLE = False

# material codes inside the compiled passes (mapped to the world's ids afterwards)
WATER, GRASS, STONE, PATH, SAND, TREE, LAVA, COAL, IRON, DIAMOND = range(10)
NAMES = ("water", "grass", "stone", "path", "sand", "tree", "lava", "coal", "iron", "diamond")
COW, ZOMBIE, SKELETON = range(3)
# draws per cell at most: 3 in the material pass (coal, iron, diamond), 3 in the object pass
DRAWS_PER_CELL = 6

if AVAILABLE:

    @njit(cache=True)
    def _simplex(x, y, z, size, perm, grad):
        # crafter's _simplex with one size of weight 1: (0 + 1 * noise) / 1 == noise. All
        # arguments are floats (one compiled signature); small integers convert exactly, so
        # x / size is the same float as crafter's int / int.
        return _noise3(x / size, y / size, z, perm, grad)

    @njit(cache=True)
    def _fields(w, h, perm, grad):
        out = np.empty((5, w, h))
        for x in range(w):
            for y in range(h):
                xf, yf = float(x), float(y)
                out[0, x, y] = _simplex(xf, yf, 8.0, 3.0, perm, grad)
                out[1, x, y] = _simplex(xf, yf, 3.0, 15.0, perm, grad)
                out[2, x, y] = _simplex(xf, yf, 3.0, 5.0, perm, grad)
                out[3, x, y] = _simplex(xf, yf, 0.0, 15.0, perm, grad)
                out[4, x, y] = _simplex(xf, yf, 0.0, 5.0, perm, grad)
        return out

    @njit(cache=True)
    def _materials(start, water, mountain, perm, grad, uniforms):
        w, h = start.shape
        mat = np.empty((w, h), np.uint8)
        tunnels = np.zeros((w, h), np.bool_)
        k = 0
        for xi in range(w):
            for yi in range(h):
                x, y = float(xi), float(yi)
                m = mountain[xi, yi]
                wa = water[xi, yi]
                if start[xi, yi] > 0.5:
                    mat[xi, yi] = GRASS
                elif m > 0.15:
                    if _simplex(x, y, 6.0, 7.0, perm, grad) > 0.15 and m > 0.3:  # cave
                        mat[xi, yi] = PATH
                    elif _simplex(2.0 * x, y / 5.0, 7.0, 3.0, perm, grad) > 0.4:  # horizontal
                        mat[xi, yi] = PATH
                        tunnels[xi, yi] = True
                    elif _simplex(x / 5.0, 2.0 * y, 7.0, 3.0, perm, grad) > 0.4:  # vertical
                        mat[xi, yi] = PATH
                        tunnels[xi, yi] = True
                    else:
                        done = False
                        if _simplex(x, y, 1.0, 8.0, perm, grad) > 0:
                            k += 1
                            if uniforms[k - 1] > 0.85:
                                mat[xi, yi] = COAL
                                done = True
                        if not done and _simplex(x, y, 2.0, 6.0, perm, grad) > 0.4:
                            k += 1
                            if uniforms[k - 1] > 0.75:
                                mat[xi, yi] = IRON
                                done = True
                        if not done and m > 0.18:
                            k += 1
                            if uniforms[k - 1] > 0.994:
                                mat[xi, yi] = DIAMOND
                                done = True
                        if not done:
                            if m > 0.3 and _simplex(x, y, 6.0, 5.0, perm, grad) > 0.35:
                                mat[xi, yi] = LAVA
                            else:
                                mat[xi, yi] = STONE
                elif 0.25 < wa and wa <= 0.35 and _simplex(x, y, 4.0, 9.0, perm, grad) > -0.2:
                    mat[xi, yi] = SAND
                elif 0.3 < wa:
                    mat[xi, yi] = WATER
                else:  # grassland
                    mat[xi, yi] = GRASS
                    if _simplex(x, y, 5.0, 7.0, perm, grad) > 0:
                        k += 1
                        if uniforms[k - 1] > 0.8:
                            mat[xi, yi] = TREE
        return mat, tunnels, k

    @njit(cache=True)
    def _creatures(mat, tunnels, px, py, uniforms, k):
        w, h = mat.shape
        out = np.empty((w * h, 3), np.int64)
        n = 0
        for x in range(w):
            for y in range(h):
                c = mat[x, y]
                if c != GRASS and c != SAND and c != PATH:  # not walkable
                    continue
                d2 = (x - px) ** 2 + (y - py) ** 2  # dist > 3 <=> d2 > 9 (integers)
                kind = -1
                if d2 > 9 and c == GRASS:
                    k += 1
                    if uniforms[k - 1] > 0.985:
                        kind = COW
                if kind < 0 and d2 > 100:
                    k += 1
                    if uniforms[k - 1] > 0.993:
                        kind = ZOMBIE
                if kind < 0 and c == PATH and tunnels[x, y]:
                    k += 1
                    if uniforms[k - 1] > 0.95:
                        kind = SKELETON
                if kind >= 0:
                    out[n, 0], out[n, 1], out[n, 2] = x, y, kind
                    n += 1
        return out[:n], k


def generate_world(world, player) -> None:
    """Fills ``world`` (a fresh ``crafter.engine.World`` holding only ``player``) exactly as
    ``crafter.worldgen.generate_world`` does."""
    from crafter import objects

    rng = world.random
    simplex = OpenSimplex(seed=rng.randint(0, 2 ** 31 - 1))
    perm, grad = simplex._perm, simplex._perm_grad_index3
    w, h = world.area
    px, py = int(player.pos[0]), int(player.pos[1])
    noise = _fields(w, h, perm, grad)
    xs, ys = np.meshgrid(np.arange(w), np.arange(h), indexing="ij")
    # crafter's scalar arithmetic, elementwise in the same order
    start = 4 - np.sqrt((xs - px) ** 2 + (ys - py) ** 2)
    start += 2 * noise[0]
    start = 1 / (1 + np.exp(-start))
    water = (0 + 1 * noise[1] + 0.15 * noise[2]) + 0.1
    water -= 2 * start
    mountain = (0 + 1 * noise[3] + 0.3 * noise[4]) / (1 + 0.3)
    mountain -= 4 * start + 0.3 * water
    state = rng.get_state()
    uniforms = rng.uniform(size=DRAWS_PER_CELL * w * h)
    mat, tunnels, used = _materials(start, water, mountain, perm, grad, uniforms)
    spawns, used = _creatures(mat, tunnels, px, py, uniforms, used)
    rng.set_state(state)
    rng.uniform(size=used)  # leaves the stream where crafter's scalar draws would
    ids = np.array([_material_id(world, name) for name in NAMES], np.uint8)
    world._mat_map[:, :] = ids[mat]
    for x, y, kind in spawns.tolist():
        if kind == COW:
            world.add(objects.Cow(world, (x, y)))
        elif kind == ZOMBIE:
            world.add(objects.Zombie(world, (x, y), player))
        else:
            world.add(objects.Skeleton(world, (x, y), player))


def _material_id(world, name: str) -> int:
    if name not in world._mat_ids:  # as World.__setitem__ registers unknown names
        world._mat_ids[name] = len(world._mat_ids)
    return world._mat_ids[name]


def install(env) -> bool:
    """Makes ``env`` (a ``crafter.Env``) generate its worlds with :func:`generate_world`:
    replaces its ``reset`` with crafter 1.8's own steps around the compiled generator. Returns
    False (and changes nothing) when the compiled generator is unavailable."""
    if not AVAILABLE:
        return False
    from crafter import objects

    def reset():  # crafter.Env.reset, with the compiled world generation
        center = (env._world.area[0] // 2, env._world.area[1] // 2)
        env._episode += 1
        env._step = 0
        env._world.reset(seed=hash((env._seed, env._episode)) % (2 ** 31 - 1))
        env._update_time()
        env._player = objects.Player(env._world, center)
        env._last_health = env._player.health
        env._world.add(env._player)
        env._unlocked = set()
        generate_world(env._world, env._player)
        return env._obs()

    env.reset = reset
    return True
