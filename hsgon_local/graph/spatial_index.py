"""The graph's spatial index: ``id -> node`` dicts that also file each node under the x-z grid cells
its extent covers, so a merge compares a view only with the nodes that can be near it.

Moved out of ``graph.py`` unchanged (the rules and the measured cost are in that module's docstring and
``benchmarks/reports/graph_scaling.md``). It knows nodes only as things with ``name`` and ``extent``
(a ``(low xyz, high xyz)`` pair); it refuses nothing a dict accepts, and it does not see a node renamed in place.
"""

from __future__ import annotations

import math
from typing import Any

INDEX_CELL = 1.0  # metres: the x-z grid of the node index (a few cells per node, a few nodes per cell)


class IndexedNode:
    """A node that tells the tables holding it when its extent changes (a subclass calls ``_refile`` after
    replacing its cloud), so the cells stay current whoever replaces it."""

    def _refile(self) -> None:
        for table, key in self.__dict__.get("_tables", ()):
            table.refile(key, self)

    def _watch(self, table: NodeTable, key: str) -> None:
        tables = self.__dict__.setdefault("_tables", [])
        if not any(t is table and k == key for t, k in tables):
            tables.append((table, key))

    def _unwatch(self, table: NodeTable, key: str) -> None:
        self.__dict__["_tables"] = [(t, k) for t, k in self.__dict__.get("_tables", ()) if not (t is table and k == key)]


class NodeTable(dict):  # type: ignore[type-arg]
    """The graph's ``id -> node`` dict, which also files each node under the cells of an x-z grid
    (``INDEX_CELL``) its extent covers, keyed by label for objects. ``near`` then finds the nodes a
    view can possibly match without looking at the rest: per-frame merge cost stops growing with the
    graph. Every way of changing the dict, and a node's cloud being replaced, keeps the cells current;
    ``near`` lists nodes oldest first, the dict's own order, so a search through it decides exactly as
    a scan of the whole dict does. It refuses nothing a dict accepts, but renaming a node in place is
    not seen (labels never change in a merge)."""

    def __init__(self, by_name: bool) -> None:
        super().__init__()
        self._by_name = by_name
        self._cells: dict[tuple[str | None, int, int], set[str]] = {}
        self._filed: dict[str, list[tuple[str | None, int, int]]] = {}
        self._order: dict[str, int] = {}
        self._sequence = 0

    def __reduce__(self) -> tuple[Any, ...]:  # copies and pickles rebuild the cells from the nodes
        return (self.__class__, (self._by_name,), None, None, iter(self.items()))

    def __setitem__(self, key: str, node: Any) -> None:
        if key in self:
            self._unfile(key, dict.__getitem__(self, key))
        else:
            self._order[key] = self._sequence
            self._sequence += 1
        super().__setitem__(key, node)
        self._file(key, node)

    def __delitem__(self, key: str) -> None:
        node = dict.__getitem__(self, key)
        super().__delitem__(key)
        self._unfile(key, node)
        del self._order[key]

    def pop(self, key: str, *default: Any) -> Any:
        if key not in self:
            if default:
                return default[0]
            raise KeyError(key)
        node = dict.__getitem__(self, key)
        del self[key]
        return node

    def popitem(self) -> tuple[str, Any]:
        if not self:
            raise KeyError("popitem(): the table is empty")
        key = next(reversed(self))
        return key, self.pop(key)

    def clear(self) -> None:
        for key in list(self):
            del self[key]

    def update(self, *args: Any, **kwargs: Any) -> None:
        for key, node in dict(*args, **kwargs).items():
            self[key] = node

    def __ior__(self, other: Any) -> NodeTable:
        self.update(other)
        return self

    def setdefault(self, key: str, default: Any = None) -> Any:
        if key not in self:
            self[key] = default
        return dict.__getitem__(self, key)

    def with_copies(self) -> NodeTable:
        """A table of copies of the nodes (their ``copy()``), filed in the same cells and order without
        recomputing them: what a copied graph holds."""
        twin = NodeTable(self._by_name)
        dict.update(twin, ((key, node.copy()) for key, node in self.items()))
        twin._cells = {cell: set(keys) for cell, keys in self._cells.items()}
        twin._filed = dict(self._filed)  # lists that are replaced, never changed in place
        twin._order, twin._sequence = dict(self._order), self._sequence
        for key, node in dict.items(twin):
            if isinstance(node, IndexedNode):
                node._watch(twin, key)
        return twin

    def refile(self, key: str, node: Any) -> None:
        """The node's extent changed: move it to the cells of the new one."""
        if key in self and dict.__getitem__(self, key) is node:
            self._drop_cells(key)
            self._add_cells(key, node)

    def near(self, extent: tuple[list[float], list[float]], pad: float, name: str | None = None) -> list[Any]:
        """The nodes (labelled ``name`` in a by-label table) filed in a cell that ``extent``, grown by
        ``pad`` in x and z, covers: a superset of those whose extent comes that close. Oldest first."""
        keys: set[str] = set()
        for cell in _cells_of(extent, pad, name if self._by_name else None):
            keys.update(self._cells.get(cell, ()))
        return [dict.__getitem__(self, k) for k in sorted(keys, key=self._order.__getitem__)]

    def _file(self, key: str, node: Any) -> None:
        if isinstance(node, IndexedNode):
            node._watch(self, key)
        self._add_cells(key, node)

    def _unfile(self, key: str, node: Any) -> None:
        if isinstance(node, IndexedNode):
            node._unwatch(self, key)
        self._drop_cells(key)

    def _add_cells(self, key: str, node: Any) -> None:
        cells = _cells_of(node.extent, 0.0, node.name if self._by_name else None)
        self._filed[key] = cells
        for cell in cells:
            self._cells.setdefault(cell, set()).add(key)

    def _drop_cells(self, key: str) -> None:
        for cell in self._filed.pop(key, ()):
            members = self._cells[cell]
            members.discard(key)
            if not members:
                del self._cells[cell]


def _cells_of(extent: tuple[list[float], list[float]], pad: float, name: str | None) -> list[tuple[str | None, int, int]]:
    (x0, _, z0), (x1, _, z1) = extent
    xs = range(math.floor((x0 - pad) / INDEX_CELL), math.floor((x1 + pad) / INDEX_CELL) + 1)
    zs = range(math.floor((z0 - pad) / INDEX_CELL), math.floor((z1 + pad) / INDEX_CELL) + 1)
    return [(name, i, j) for i in xs for j in zs]
