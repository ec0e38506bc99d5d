"""Every stage the project offers. pipeline.yaml can name only stages registered here."""

from runner.types import Registry

REGISTRY = Registry.of()
