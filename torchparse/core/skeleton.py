"""Part trees: which part hangs from which, how big each part is, and which parts mirror each other."""

from __future__ import annotations

from collections.abc import Sequence

__all__ = ["HUMAN10_NAMES", "PARSE_JOINTS", "PARSE_MIRROR", "Skeleton"]

HUMAN10_NAMES = (
    "torso",
    "head",
    "left_upper_arm",
    "left_lower_arm",
    "right_upper_arm",
    "right_lower_arm",
    "left_upper_leg",
    "left_lower_leg",
    "right_upper_leg",
    "right_lower_leg",
)

# Joint order of PARSE and LSP (0-based); "right" is the person's right.
PARSE_JOINTS = (
    "right_ankle", "right_knee", "right_hip", "left_hip", "left_knee", "left_ankle",
    "right_wrist", "right_elbow", "right_shoulder", "left_shoulder", "left_elbow", "left_wrist",
    "neck", "head_top",
)  # fmt: skip
# Joint permutation of a horizontal flip.
PARSE_MIRROR = (5, 4, 3, 2, 1, 0, 11, 10, 9, 8, 7, 6, 12, 13)


class Skeleton:
    """A tree of ``K`` rectangular parts.

    Args:
        names: ``K`` unique part names.
        parents: ``K`` parent indices; exactly one part (the root) has parent ``-1``.
        part_sizes: ``K`` pairs ``(h, w)`` of positive integers in feature-map pixels: ``h`` is the
            part's length along its axis (from its anchor away from the parent), ``w`` its width.
        symmetric_pairs: pairs of part indices or names that are left/right mirror images of each
            other (they share colour models and are swapped by horizontal flips).

    Convention:
        Part ``i`` is anchored at the end where it joins its parent (the "top of the patch").
        ``order`` lists the parts root first such that every parent precedes its children.

    Raises:
        ValueError: with a message naming the problem (lengths differ, no root or several roots,
            a cycle, an out-of-range parent, a non-positive size, duplicate names, bad pairs).

    Examples:
        >>> sk = Skeleton(["torso", "left_arm", "right_arm"], [-1, 0, 0], [(4, 3), (3, 1), (3, 1)],
        ...               symmetric_pairs=[("left_arm", "right_arm")])
        >>> sk.root, sk.order, sk.symmetric_pairs
        (0, (0, 1, 2), ((1, 2),))
    """

    def __init__(
        self,
        names: Sequence[str],
        parents: Sequence[int],
        part_sizes: Sequence[tuple[int, int]],
        symmetric_pairs: Sequence[tuple[int | str, int | str]] = (),
    ) -> None:
        names = [str(n) for n in names]
        parents = [int(p) for p in parents]
        sizes = [tuple(int(v) for v in s) for s in part_sizes]
        k = len(names)
        if k == 0:
            raise ValueError("a Skeleton needs at least one part")
        if len(parents) != k or len(sizes) != k:
            raise ValueError(
                f"names, parents and part_sizes must have one entry per part: got {k} names, "
                f"{len(parents)} parents and {len(sizes)} sizes"
            )
        duplicates = sorted({n for n in names if names.count(n) > 1})
        if duplicates:
            raise ValueError(f"part names must be unique; repeated: {duplicates}")
        for i, (name, size) in enumerate(zip(names, sizes, strict=True)):
            if len(size) != 2 or min(size) <= 0:
                raise ValueError(f"part {i} ({name!r}) needs a size (h, w) of two positive integers, got {size}")
        roots = [i for i, p in enumerate(parents) if p == -1]
        if len(roots) != 1:
            raise ValueError(f"a Skeleton needs exactly one root (parent -1); found {len(roots)}: {roots}")
        for i, p in enumerate(parents):
            if p != -1 and not 0 <= p < k:
                raise ValueError(f"part {i} ({names[i]!r}) has parent {p}, outside 0..{k - 1}")
            if p == i:
                raise ValueError(f"part {i} ({names[i]!r}) is its own parent")
        self.names: tuple[str, ...] = tuple(names)
        self.parents: tuple[int, ...] = tuple(parents)
        self.part_sizes: tuple[tuple[int, int], ...] = tuple(sizes)  # type: ignore[assignment]
        self.root: int = roots[0]
        self.order: tuple[int, ...] = self._topological_order()
        self.symmetric_pairs: tuple[tuple[int, int], ...] = self._pairs(symmetric_pairs)

    def _topological_order(self) -> tuple[int, ...]:
        order = [self.root]
        frontier = [self.root]
        while frontier:
            node = frontier.pop()
            kids = self.children(node)
            order.extend(kids)
            frontier.extend(kids)
        if len(order) != len(self.names):
            stuck = sorted(set(range(len(self.names))) - set(order))
            raise ValueError(
                f"parts {[self.names[i] for i in stuck]} do not reach the root: the parent links form a cycle"
            )
        return tuple(order)

    def _pairs(self, pairs: Sequence[tuple[int | str, int | str]]) -> tuple[tuple[int, int], ...]:
        out: list[tuple[int, int]] = []
        seen: set[int] = set()
        for pair in pairs:
            if len(pair) != 2:
                raise ValueError(f"a symmetric pair has two parts, got {pair!r}")
            a, b = (self.index(p) for p in pair)
            if a == b:
                raise ValueError(f"part {self.names[a]!r} cannot be its own mirror")
            if a in seen or b in seen:
                raise ValueError(f"part {self.names[a if a in seen else b]!r} is in more than one symmetric pair")
            seen.update((a, b))
            out.append((a, b))
        return tuple(out)

    def index(self, part: int | str) -> int:
        """Index of a part given by name or index.

        Examples:
            >>> sk = Skeleton(["torso", "head"], [-1, 0], [(3, 2), (2, 2)])
            >>> sk.index("head"), sk.index(0)
            (1, 0)
        """
        if isinstance(part, str):
            if part not in self.names:
                raise ValueError(f"no part named {part!r}; parts are {list(self.names)}")
            return self.names.index(part)
        part = int(part)
        if not 0 <= part < len(self.names):
            raise ValueError(f"part index {part} outside 0..{len(self.names) - 1}")
        return part

    def __len__(self) -> int:
        return len(self.names)

    @property
    def num_parts(self) -> int:
        """``K``, the number of parts.

        Examples:
            >>> Skeleton.human10().num_parts
            10
        """
        return len(self.names)

    def children(self, part: int) -> list[int]:
        """The parts whose parent is part ``i``, in part order.

        Examples:
            >>> sk = Skeleton.human10()
            >>> sk.children(0), sk.children(2), sk.children(3)
            ([1, 2, 4, 6, 8], [3], [])
        """
        return [i for i, p in enumerate(self.parents) if p == part]

    def mirror(self, part: int) -> int:
        """The part's left/right counterpart (itself if it has none).

        Examples:
            >>> sk = Skeleton.human10()
            >>> sk.names[sk.mirror(2)], sk.mirror(0)
            ('right_upper_arm', 0)
        """
        for a, b in self.symmetric_pairs:
            if part == a:
                return b
            if part == b:
                return a
        return part

    @property
    def mirror_permutation(self) -> list[int]:
        """``perm[i]`` is the part that part ``i`` becomes under a horizontal flip.

        Examples:
            >>> Skeleton.human10().mirror_permutation
            [0, 1, 4, 5, 2, 3, 8, 9, 6, 7]
        """
        return [self.mirror(i) for i in range(len(self.names))]

    def to_dict(self) -> dict:
        """Plain-data form (for checkpoints loadable with ``torch.load(weights_only=True)``).

        Examples:
            >>> Skeleton(["torso", "head"], [-1, 0], [(3, 2), (2, 2)]).to_dict()
            {'names': ['torso', 'head'], 'parents': [-1, 0], 'part_sizes': [[3, 2], [2, 2]], 'symmetric_pairs': []}
        """
        return {
            "names": list(self.names),
            "parents": list(self.parents),
            "part_sizes": [list(s) for s in self.part_sizes],
            "symmetric_pairs": [list(p) for p in self.symmetric_pairs],
        }

    @classmethod
    def from_dict(cls, data: dict) -> Skeleton:
        """Rebuild from :meth:`to_dict`.

        Examples:
            >>> sk = Skeleton.human10()
            >>> Skeleton.from_dict(sk.to_dict()) == sk
            True
        """
        return cls(
            data["names"],
            data["parents"],
            [tuple(s) for s in data["part_sizes"]],
            [tuple(p) for p in data.get("symmetric_pairs", ())],
        )

    def __eq__(self, other: object) -> bool:
        return isinstance(other, Skeleton) and self.to_dict() == other.to_dict()

    def __repr__(self) -> str:
        return f"Skeleton(names={list(self.names)}, parents={list(self.parents)}, part_sizes={list(self.part_sizes)})"

    @classmethod
    def human10(cls, part_sizes: Sequence[tuple[int, int]] | None = None) -> Skeleton:
        """The paper's 10-part human: torso (root), head, upper/lower arms, upper/lower legs.

        Default sizes ``(h, w)`` fit people about 150 px tall (PARSE); learning code replaces them
        with sizes measured on training data.

        Examples:
            >>> sk = Skeleton.human10()
            >>> sk.names[sk.root], sk.parents[3], sk.part_sizes[1], len(sk.symmetric_pairs)
            ('torso', 2, (24, 18), 4)
        """
        if part_sizes is None:
            part_sizes = [
                (50, 30),
                (24, 18),
                (28, 12),
                (26, 10),
                (28, 12),
                (26, 10),
                (36, 16),
                (36, 12),
                (36, 16),
                (36, 12),
            ]
        parents = [-1, 0, 0, 2, 0, 4, 0, 6, 0, 8]
        pairs = [(2, 4), (3, 5), (6, 8), (7, 9)]
        return cls(HUMAN10_NAMES, parents, part_sizes, pairs)
