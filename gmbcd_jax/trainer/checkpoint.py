"""Full-state checkpoints with orbax: save after every chunk, restore the newest good one."""
from __future__ import annotations

import os
import shutil
from typing import Any

import jax
import numpy as np
import orbax.checkpoint as ocp


class CheckpointError(RuntimeError):
    """A checkpoint could not be written or no usable checkpoint could be read."""


def _is_key(x) -> bool:
    return isinstance(x, jax.Array) and jax.dtypes.issubdtype(x.dtype, jax.dtypes.prng_key)


def to_saveable(tree) -> dict:
    """The non-empty leaves by flat index, typed PRNG keys as raw uint32 data (orbax stores
    plain, non-empty arrays)."""
    leaves = jax.tree.leaves(tree)
    return {f"{i:05d}": jax.random.key_data(x) if _is_key(x) else x
            for i, x in enumerate(leaves) if np.size(x) > 0}


def from_saveable(flat: dict, like):
    """Inverse of to_saveable, with `like` giving the structure and the empty leaves."""
    leaves, treedef = jax.tree.flatten(like)
    out = [leaf if f"{i:05d}" not in flat else
           (jax.random.wrap_key_data(flat[f"{i:05d}"]) if _is_key(leaf) else flat[f"{i:05d}"])
           for i, leaf in enumerate(leaves)]
    return jax.tree.unflatten(treedef, out)


class Checkpointer:
    """Keeps the `keep` newest complete checkpoints of a run directory, indexed by episode."""

    def __init__(self, directory: str | os.PathLike, keep: int = 2):
        self.directory = os.path.abspath(directory)
        self._mngr = ocp.CheckpointManager(
            self.directory, options=ocp.CheckpointManagerOptions(max_to_keep=keep, create=True))

    def steps(self) -> list[int]:
        return sorted(self._mngr.all_steps())

    def save(self, episode: int, state: Any) -> None:
        try:
            self._mngr.save(episode, args=ocp.args.StandardSave(to_saveable(state)), force=True)
            self._mngr.wait_until_finished()
        except Exception as e:  # a failed write must stop the run, not be swallowed
            raise CheckpointError(f"writing the checkpoint of episode {episode} in "
                                  f"{self.directory} failed: {e}") from e

    def restore_latest(self, like: Any) -> tuple[int, Any]:
        """(episode, state) of the newest checkpoint that reads back whole and finite-shaped; the
        corrupted newer ones are reported and moved aside (`<episode>.unusable`), so that the run
        can write those episodes again."""
        errors, saveable = [], to_saveable(like)
        abstract = jax.tree.map(ocp.utils.to_shape_dtype_struct, saveable)
        for episode in reversed(self.steps()):
            try:
                raw = self._mngr.restore(episode, args=ocp.args.StandardRestore(abstract))
                _check_like(raw, saveable)
            except Exception as e:
                errors.append(f"episode {episode}: {type(e).__name__}: {''.join(str(e).splitlines()[:1])}")
                print(f"[gmbcd_jax] checkpoint of episode {episode} in {self.directory} is unusable "
                      f"({type(e).__name__}); trying an older one")
                continue
            self._set_aside([s for s in self.steps() if s > episode])
            return episode, from_saveable(raw, like)
        raise CheckpointError(f"no usable checkpoint in {self.directory} ("
                              + ("; ".join(errors) if errors else "none written yet")
                              + "): pass --force to start the run over")

    def _set_aside(self, episodes: list[int]) -> None:
        for episode in episodes:
            path = os.path.join(self.directory, str(episode))
            shutil.rmtree(f"{path}.unusable", ignore_errors=True)  # an earlier one of that episode
            os.replace(path, f"{path}.unusable")
            print(f"[gmbcd_jax] moved the unusable checkpoint of episode {episode} to {path}.unusable")
        self._mngr.reload()

    def close(self) -> None:
        self._mngr.close()


def _check_like(tree, like) -> None:
    for a, b in zip(jax.tree.leaves(tree), jax.tree.leaves(like)):
        if np.shape(a) != np.shape(b) or np.asarray(a).dtype != np.asarray(b).dtype:
            raise CheckpointError(f"leaf of shape {np.shape(a)} {np.asarray(a).dtype} where "
                                  f"{np.shape(b)} {np.asarray(b).dtype} was expected")
