"""Keypoint sets as data: names, a tree for the articulation, and a registry."""

from __future__ import annotations

from dataclasses import dataclass, field


@dataclass(frozen=True)
class KeypointSet:
    """A named keypoint convention.

    names: the K keypoint names in order.
    parents: K parent indices (-1 for roots) forming the tree the articulation walks, or None
        for a set that is only a data convention (it is then converted to a set with a tree).
    description: one line for `kama keypoints`.
    base: the registered set this one extends (its first names are the base's, in the base's
        order, with the same tree), or None. Tables keyed by a set (the articulation's torso and
        hinge tables) fall back to the base's entries, which name the same keypoints.
    """

    name: str
    names: tuple[str, ...]
    parents: tuple[int, ...] | None = None
    description: str = ""
    aliases: dict[str, str] = field(default_factory=dict)
    base: str | None = None

    def __post_init__(self) -> None:
        if len(set(self.names)) != len(self.names):
            raise ValueError(f"keypoint set {self.name!r} has duplicate names")
        if self.parents is not None:
            if len(self.parents) != len(self.names):
                raise ValueError(f"keypoint set {self.name!r}: {len(self.parents)} parents for {len(self.names)} names")
            for k, p in enumerate(self.parents):
                if p >= len(self.names) or p == k:
                    raise ValueError(f"keypoint set {self.name!r}: bad parent {p} for {self.names[k]!r}")

    @property
    def num_keypoints(self) -> int:
        return len(self.names)

    def index(self, name: str) -> int:
        name = self.aliases.get(name, name)
        try:
            return self.names.index(name)
        except ValueError:
            raise KeyError(
                f"unknown keypoint {name!r} in set {self.name!r}; known: {', '.join(self.names)}"
            ) from None

    def indices(self, names) -> list[int]:
        return [self.index(n) for n in names]

    def children(self) -> list[list[int]]:
        if self.parents is None:
            raise ValueError(f"keypoint set {self.name!r} has no tree")
        out: list[list[int]] = [[] for _ in self.names]
        for k, p in enumerate(self.parents):
            if p >= 0:
                out[p].append(k)
        return out


_REGISTRY: dict[str, KeypointSet] = {}


def register_keypoint_set(kp_set: KeypointSet, overwrite: bool = False) -> KeypointSet:
    if kp_set.name in _REGISTRY and not overwrite:
        raise ValueError(f"keypoint set {kp_set.name!r} is already registered")
    if kp_set.base is not None:
        base = get_keypoint_set(kp_set.base)
        n = base.num_keypoints
        if kp_set.names[:n] != base.names or (kp_set.parents or ())[:n] != (base.parents or ()):
            raise ValueError(
                f"keypoint set {kp_set.name!r} extends {base.name!r} but does not start with its names and tree"
            )
    _REGISTRY[kp_set.name] = kp_set
    return kp_set


def get_keypoint_set(name: str | KeypointSet) -> KeypointSet:
    if isinstance(name, KeypointSet):
        return name
    try:
        return _REGISTRY[name]
    except KeyError:
        raise KeyError(
            f"unknown keypoint set {name!r}; known sets: {', '.join(sorted(_REGISTRY))}"
        ) from None


def set_lineage(name: str | KeypointSet) -> tuple[str, ...]:
    """The set's name, then its base's, its base's base's, ...: the keys to look a per-set
    table up by, most specific first."""
    out = []
    kp: KeypointSet | None = get_keypoint_set(name)
    while kp is not None:
        out.append(kp.name)
        kp = get_keypoint_set(kp.base) if kp.base is not None else None
    return tuple(out)


def keypoint_sets() -> list[str]:
    return sorted(_REGISTRY)
