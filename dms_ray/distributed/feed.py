"""The generation job's input, fed while the driver plans: the actors start first.

Ray Data starts an actor pool when its pipeline starts, and a pipeline built with
``ray.data.from_items`` can only start once every unit is known, so the actors' start (a
process, torch and diffusers imports, the model load: 9-12 s per actor on 2 cores) used to
follow the whole plan. Here the pipeline's source is one streaming read task that takes the
units, in order, from a :class:`UnitFeed` actor the driver fills as it plans:

- the driver starts the pipeline (and so the actors) right after listing the input, then
  scans the output, plans, and puts the units into the feed in chunks as it builds them;
- the read task yields unit ``i`` as soon as it is in the feed (the first units sample while the
  driver is still building the last ones) and ends when the feed is closed and drained;
- unit ``i`` is always the same unit, so a read task that Ray runs again (its node lost)
  yields the same blocks in the same order, and one block is still one unit, one actor call and
  one content-named part (``dms_ray.generate.outputs``): exactly-once is unchanged.
"""

from __future__ import annotations

import asyncio
from typing import Any

import ray

# Ray Data and pyarrow are imported where they are used, not here: the feed actor's process
# imports this module, and it starts beside the actors that are importing torch (2 cores).


@ray.remote(num_cpus=0)
class UnitFeed:
    """The units of one job, appended by the driver, read by index by the read task (an
    async actor: a ``get`` waits for its unit without holding a thread)."""

    def __init__(self) -> None:
        self.units: list[dict[str, Any]] = []
        self.closed = False
        self._changed = asyncio.Event()

    def _wake(self) -> None:
        self._changed.set()
        self._changed = asyncio.Event()

    async def put(self, units: list[dict[str, Any]]) -> int:
        """Append ``units`` (rows of ``unit_rows``); the feed's length."""
        self.units.extend(units)
        self._wake()
        return len(self.units)

    async def close(self) -> int:
        """No more units: the read task ends after the last one."""
        self.closed = True
        self._wake()
        return len(self.units)

    async def get(self, i: int) -> dict[str, Any] | None:
        """Unit ``i`` once it is in the feed; None when the feed closed before it."""
        while i >= len(self.units) and not self.closed:
            await self._changed.wait()
        return self.units[i] if i < len(self.units) else None


def feed_source(feed: Any) -> Any:
    """A Ray Data ``Datasource`` of one read task yielding ``feed``'s units in order, one block
    per unit."""
    import pyarrow as pa
    from ray.data.block import BlockMetadata
    from ray.data.datasource import Datasource, ReadTask

    class FeedSource(Datasource):
        def estimate_inmemory_data_size(self) -> int | None:
            return None

        def get_read_tasks(self, parallelism: int, per_task_row_limit: int | None = None,
                           data_context: Any = None) -> list[ReadTask]:
            def read() -> Any:
                i = 0
                while (unit := ray.get(feed.get.remote(i))) is not None:
                    yield pa.Table.from_pylist([unit])
                    i += 1

            return [ReadTask(read, BlockMetadata(num_rows=None, size_bytes=None, exec_stats=None,
                                                 input_files=None))]

    return FeedSource()
