"""One way to register, configure and build each family of components: backbones, planners, tasks, costs.

A family is a ``Registry`` of config dataclasses. Each config class has
a ``PRESETS`` class attribute (preset name -> field overrides) and a
``build(...)`` method that makes the component; ``registry.config(name,
preset, **overrides)`` applies the class defaults, then the preset, then the
overrides, and every mistake (an unknown name, preset or option) is a
``ValueError`` that lists what is known. Example::

    from pcflow.registry import Registry

    PLANNERS = Registry("planner")

    @PLANNERS.register("mppi")
    @dataclass(frozen=True)
    class MPPIConfig(PlannerConfig):
        PRESETS: ClassVar[dict[str, dict]] = {"cpu": {"num_samples": 32}}
        def build(self, action_low, action_high, seed=0) -> MPPI: ...

    PLANNERS.config("mppi", "cpu", horizon=5)            # MPPIConfig(num_samples=32, horizon=5, ...)
    PLANNERS.build("mppi", low, high, preset="cpu")       # the planner itself
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable, Iterator
from typing import Any, Generic, TypeVar

__all__ = ["Registry"]

ConfigT = TypeVar("ConfigT")


class Registry(Generic[ConfigT]):
    """Name -> config dataclass, for one kind of component (``kind`` names it in error messages).

    Iterating yields the names in registration order; ``registry[name]`` is
    the config class.
    """

    def __init__(self, kind: str) -> None:
        self.kind = kind
        self._classes: dict[str, type[ConfigT]] = {}

    def register(self, name: str) -> Callable[[type[ConfigT]], type[ConfigT]]:
        """Class decorator: register a config dataclass under ``name`` (also set as its ``name`` attribute)."""

        def decorate(config_class: type[ConfigT]) -> type[ConfigT]:
            if not dataclasses.is_dataclass(config_class):
                raise TypeError(f"a {self.kind} config must be a dataclass, got {config_class!r}")
            if name in self._classes and self._classes[name] is not config_class:
                raise ValueError(f"a {self.kind} named {name!r} is already registered")
            config_class.name = name
            self._classes[name] = config_class
            return config_class

        return decorate

    def __iter__(self) -> Iterator[str]:
        return iter(self._classes)

    def __len__(self) -> int:
        return len(self._classes)

    def __contains__(self, name: object) -> bool:
        return name in self._classes

    def __getitem__(self, name: str) -> type[ConfigT]:
        if name not in self._classes:
            raise ValueError(f"unknown {self.kind} {name!r}; {self.kind}s: {sorted(self._classes)}")
        return self._classes[name]

    def names(self) -> list[str]:
        """The registered names, sorted."""
        return sorted(self._classes)

    def presets(self, name: str) -> list[str]:
        """The preset names of ``name``, sorted."""
        return sorted(getattr(self[name], "PRESETS", {}))

    def options(self, name: str) -> list[str]:
        """The config fields of ``name`` (what ``overrides`` may set), sorted."""
        return sorted(f.name for f in dataclasses.fields(self[name]))

    def config(self, name: str, preset: str | None = None, **overrides: Any) -> ConfigT:
        """The config of ``name``: the class defaults, then ``preset``'s overrides (None: none), then ``overrides``."""
        config_class = self[name]
        fields: dict[str, Any] = {}
        if preset is not None:
            presets = getattr(config_class, "PRESETS", {})
            if preset not in presets:
                raise ValueError(f"{self.kind} {name!r} has no preset {preset!r}; presets: {sorted(presets)}")
            fields.update(presets[preset])
        unknown = sorted(set(overrides) - set(self.options(name)))
        if unknown:
            raise ValueError(f"unknown option(s) {unknown} for {self.kind} {name!r}; options: {self.options(name)}")
        return config_class(**{**fields, **overrides})

    def build(self, name: str, *args: Any, preset: str | None = None, **overrides: Any) -> Any:
        """``self.config(name, preset, **overrides).build(*args)``: the component itself."""
        return self.config(name, preset, **overrides).build(*args)
