"""Start-up speed of a pipeline process: the stages imported on a background thread while the views
load (``prewarm``; ``run_pipeline`` waits for it with ``await_prewarm``), and ``import open3d`` kept
from importing its plotly drawing (dash, plotly), which the pipeline never uses."""

from __future__ import annotations

import importlib.abc
import importlib.machinery
import logging
import sys
import threading

from supportmap.config import Config

log = logging.getLogger(__name__)


class _NoPlotly(importlib.abc.MetaPathFinder, importlib.abc.Loader):
    """Stands in for ``open3d.visualization.draw_plotly``, which imports dash and plotly on ``import open3d``.

    The pipeline never draws with plotly; the import costs ~0.5 CPU s (about a sixth of a run's start-up).
    Calling any of the module's functions raises ImportError.
    """

    NAME = "open3d.visualization.draw_plotly"

    def find_spec(self, name, path, target=None):  # noqa: ANN001 - importlib protocol
        return importlib.machinery.ModuleSpec(name, self) if name == self.NAME else None

    def create_module(self, spec):  # noqa: ANN001
        return None

    def exec_module(self, module) -> None:  # noqa: ANN001
        def missing(*args, **kwargs):
            raise ImportError("open3d's plotly drawing is not loaded in a supportmap pipeline process")

        for name in ("get_plotly_fig", "draw_plotly", "draw_plotly_server"):
            setattr(module, name, missing)


def skip_open3d_plotly() -> None:
    """Keep ``import open3d`` from importing dash and plotly in this process (only before open3d is imported)."""
    if "open3d" not in sys.modules and not any(isinstance(f, _NoPlotly) for f in sys.meta_path):
        sys.meta_path.insert(0, _NoPlotly())


LATER_STAGES = ("supportmap.inference.support", "supportmap.multiview.region_table", "supportmap.multiview.fusion",
                "supportmap.multiview.projection", "supportmap.inference.order", "supportmap.overlays",
                "supportmap.report")


def prewarm(config: Config) -> threading.Thread | None:
    """Import the stages on a daemon thread, so that their import runs beside loading the views (which
    leaves a core idle while OpenCV decodes); :func:`run_pipeline` waits for it. None when switched off."""
    skip_open3d_plotly()
    if not config.pipeline.prewarm:
        return None
    names = (() if config.pipeline.use_given_poses else ("supportmap.registration.sequence",)) \
        + (("supportmap.inference.segmentation",) if config.segmentation.regions == "segment" else ()) \
        + LATER_STAGES

    def run() -> None:
        import importlib

        for name in names:
            if name in sys.modules:
                continue
            try:
                importlib.import_module(name)
            except Exception:  # noqa: BLE001 - the stage call itself reports a missing or broken stage
                log.debug("prewarm: %s not importable", name, exc_info=True)

    global _prewarm_thread
    if _prewarm_thread is not None and _prewarm_thread.is_alive():
        return _prewarm_thread
    thread = threading.Thread(target=run, name="prewarm", daemon=True)
    thread.start()
    _prewarm_thread = thread
    return thread


_prewarm_thread: threading.Thread | None = None


def await_prewarm() -> None:
    """Wait for the background imports started by :func:`prewarm`: two threads importing the same package
    at once can see it half-initialised, so no stage is imported while they run."""
    if _prewarm_thread is not None:
        _prewarm_thread.join()
