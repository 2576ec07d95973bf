"""Thread counts of the native libraries, set once per process (the server and each tracking worker)."""

from __future__ import annotations


def configure_threads() -> None:
    """One thread per call inside OpenCV, onnxruntime (set per session) and FAISS: the engine's
    pool runs calls side by side, and nested thread pools would only fight over the cores."""
    import cv2
    import faiss

    cv2.setNumThreads(1)
    faiss.omp_set_num_threads(1)
