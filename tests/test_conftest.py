"""The order conftest.py gives the tests under pytest-xdist: every process's share of the
list starts with slow tests, the order is only permuted, and it is left alone without xdist
or for a selection too small to share."""

from __future__ import annotations

import importlib.util
from pathlib import Path
from types import SimpleNamespace

ROOT = Path(__file__).resolve().parent.parent
_spec = importlib.util.spec_from_file_location("root_conftest", ROOT / "conftest.py")
root_conftest = importlib.util.module_from_spec(_spec)
_spec.loader.exec_module(root_conftest)


class Item:
    def __init__(self, name: str, slow: bool):
        self.name, self.slow = name, slow

    def get_closest_marker(self, name: str):
        return object() if name == "slow" and self.slow else None

    def __repr__(self) -> str:
        return self.name


def _items(fast_before: int, slow: int, fast_after: int) -> list[Item]:
    return (
        [Item(f"a{i}", False) for i in range(fast_before)]
        + [Item(f"slow{i}", True) for i in range(slow)]
        + [Item(f"b{i}", False) for i in range(fast_after)]
    )


def _shares(n: int, workers: int) -> list[tuple[int, int]]:
    """The contiguous shares pytest-xdist's worksteal first hands ``workers`` processes."""
    out, start, left = [], 0, n
    for w in range(workers):
        size = left // (workers - w)
        out.append((start, start + size))
        start, left = start + size, left - size
    return out


def _order(items, workers):
    config = SimpleNamespace(workerinput={"workercount": workers}) if workers else object()
    root_conftest.pytest_collection_modifyitems(config, items)
    return items


def test_every_share_starts_with_its_slow_tests_and_nothing_is_lost():
    for workers, slow in ((2, 9), (2, 1), (3, 7), (4, 10)):
        items = _items(40, slow, 60)
        before = [i.name for i in items]
        order = _order(items, workers)
        assert sorted(i.name for i in order) == sorted(before)
        dealt = 0
        for start, stop in _shares(len(order), workers):
            share = order[start:stop]
            n = sum(i.slow for i in share)
            assert all(i.slow for i in share[:n]) and not any(i.slow for i in share[n:])
            assert n >= slow // workers, (workers, slow, share[:n])
            dealt += n
        assert dealt == slow
        # the later slow tests (the later notebooks) come first
        assert order[0].name == f"slow{slow - 1}"
        # the short tests keep their order
        fast = [i.name for i in order if not i.slow]
        assert fast == [n for n in before if not n.startswith("slow")]


def test_the_order_is_left_alone_without_xdist_or_for_a_few_tests():
    for items, workers in ((_items(5, 3, 5), 0), (_items(5, 3, 5), 1), (_items(0, 5, 0), 2)):
        before = list(items)
        assert _order(items, workers) == before
