"""A tiny multi-task grid world with Multi-Task Crafter's interface, for fast tests.

The agent (white) starts in the centre of a ``grid`` x ``grid`` room; K coloured objects lie in
fixed cells (the corners first, then the middles of the walls). Task j is *touch object j*:
walking into its cell completes it (the object disappears) and gives reward 1.0 to task j.
Tasks are assigned and reassigned exactly as in :class:`~mtd.envs.MultiTaskCrafter`: the first
from the assignment distribution, the next uniformly among the open tasks when the assigned one
is completed; touching another object completes that task off-assignment. The episode
terminates when every task is completed and is truncated after ``length`` steps.

Observations are the same dict as Multi-Task Crafter's (``image`` (64, 64, 3) uint8 and the
one-hot ``task``), actions are ``Discrete(5)``: noop, left, right, up, down. A random policy
completes an assigned task in some episodes but far from all; a policy that reads the task
one-hot walks straight to it.
"""

from __future__ import annotations

from typing import Sequence

import gymnasium as gym
import numpy as np
from gymnasium import spaces

from mtd.envs.assignment import (TaskAssignment, check_action, check_can_step, check_count,
                                 check_pair, check_seed)

__all__ = ["TinyMultiTask"]

_COLORS = np.array([[230, 40, 40], [40, 200, 40], [50, 90, 240], [240, 210, 30],
                    [200, 60, 220], [40, 210, 220], [240, 140, 30], [150, 150, 150]], np.uint8)
_MOVES = np.array([[0, 0], [0, -1], [0, 1], [-1, 0], [1, 0]])  # (row, col) deltas


class TinyMultiTask(gym.Env):
    """K 'touch object j' tasks in a small room; same API as MultiTaskCrafter."""

    metadata = {"render_modes": ["rgb_array"], "render_fps": 10}

    def __init__(self, num_tasks: int = 4, grid: int = 5, length: int = 24,
                 seed: int | None = None, size: Sequence[int] = (64, 64),
                 assignment: Sequence[float] | None = None, render_mode: str | None = None):
        grid = check_count("grid", grid, 3, what="cells")
        num_tasks = check_count("num_tasks", num_tasks, 1, 8)  # 4 corners, 4 middles of walls
        length = check_count("length", length, 1, what="steps")
        size = check_pair("size", size, 1, "pixels")
        if min(size) // grid < 5:
            raise ValueError(f"size {tuple(size)!r} is too small for a {grid}-cell room: each "
                             f"cell needs at least 5 pixels, i.e. size >= {5 * grid}")
        if render_mode not in (None, "rgb_array"):
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self.num_tasks = num_tasks
        self.task_names = tuple(f"touch_{c}" for c in
                                ("red", "green", "blue", "yellow", "magenta", "cyan", "orange",
                                 "grey")[:num_tasks])
        self.action_names = ("noop", "left", "right", "up", "down")
        # size is (width, height) in pixels, as Crafter's (and so env.size) means it; the
        # image is (height, width, 3)
        width, height = size
        self._grid, self._length, self._size = grid, length, (height, width)
        self._tasks = TaskAssignment(num_tasks, assignment)
        self._default_seed = check_seed(seed)
        self.render_mode = render_mode
        g = grid - 1
        cells = [(0, 0), (0, g), (g, 0), (g, g), (0, g // 2), (g, g // 2), (g // 2, 0),
                 (g // 2, g)]
        self._objects = np.array(cells[:num_tasks])
        self.observation_space = spaces.Dict(
            image=spaces.Box(0, 255, self._size + (3,), np.uint8),
            task=spaces.Box(0, 1, (num_tasks,), np.uint8),
        )
        self.action_space = spaces.Discrete(5)
        self._cell = min(self._size) // grid
        self._pos = np.array([grid // 2, grid // 2])
        self._steps, self._started, self._done = 0, False, True

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        # The constructor's seed stands for the first reset's; a seed given there wins.
        seed = self._default_seed if seed is None else check_seed(seed)
        super().reset(seed=seed)
        self._default_seed = None  # after a reset that took it
        self._pos = np.array([self._grid // 2, self._grid // 2])
        self._tasks.reset(self.np_random)
        self._steps, self._started, self._done = 0, True, False
        info = {"assigned": self._tasks.assigned,
                "task_rewards": np.zeros(self.num_tasks, np.float32),
                "task_completed": np.zeros(self.num_tasks, bool), "discount": 1.0,
                "achievements": dict.fromkeys(self.task_names, 0)}
        return self._obs(), info

    def step(self, action):
        check_can_step(self._started, self._done)
        move = _MOVES[check_action(action, len(_MOVES))]
        self._steps += 1
        self._pos = np.clip(self._pos + move, 0, self._grid - 1)
        here = np.all(self._objects == self._pos, axis=1)
        completed_now, acted_under = self._tasks.update(here, self.np_random)
        rewards = completed_now.astype(np.float32)
        terminated = self._tasks.all_done
        truncated = bool(not terminated and self._steps >= self._length)
        self._done = terminated or truncated
        info = {"assigned": acted_under, "task_rewards": rewards, "task_completed": completed_now,
                "discount": 1.0,
                "achievements": dict(zip(self.task_names,
                                         self._tasks.completed.astype(int).tolist()))}
        return self._obs(), float(rewards[acted_under]), terminated, truncated, info

    def render(self):
        return self._image() if self.render_mode == "rgb_array" else None

    @property
    def assigned(self) -> int:
        return self._tasks.assigned

    @property
    def completed(self) -> np.ndarray:
        return self._tasks.completed.copy()

    def _image(self) -> np.ndarray:
        img = np.full(self._size + (3,), 30, np.uint8)
        c = self._cell
        for j, (r, q) in enumerate(self._objects):
            if not self._tasks.completed[j]:
                img[r * c:(r + 1) * c, q * c:(q + 1) * c] = _COLORS[j]
        r, q = self._pos
        img[r * c + 2:(r + 1) * c - 2, q * c + 2:(q + 1) * c - 2] = 255
        return img

    def _obs(self) -> dict:
        return {"image": self._image(), "task": self._tasks.onehot()}
