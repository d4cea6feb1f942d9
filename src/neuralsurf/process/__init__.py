"""Your own captures: photos or a video -> structure from motion -> a capture ``fit`` reads."""

from neuralsurf.process.pipeline import ProcessOptions, ProcessResult, process

__all__ = ["ProcessOptions", "ProcessResult", "process"]
