"""numpy's BLAS kept on the calling thread while the steps after the network run."""

from __future__ import annotations

import numpy as np
import pytest
from threadpoolctl import threadpool_info

from gpv_pose_core.model.hardware import numpy_blas_on_calling_thread


def _blas_threads() -> list[int]:
    # numpy's own BLAS (its wheels bundle it under numpy.libs); libraries loaded after the
    # guard's first use (e.g. scipy's) are not limited, and run none of numpy's products
    return [lib["num_threads"] for lib in threadpool_info()
            if lib["user_api"] == "blas" and "numpy" in lib["filepath"]]


def test_the_context_sets_numpys_blas_to_one_thread_and_restores_it() -> None:
    np.ones((4, 4)) @ np.ones((4, 4))  # numpy's BLAS is loaded
    before = _blas_threads()
    if not before:
        pytest.skip("no BLAS library that threadpoolctl can see")
    with numpy_blas_on_calling_thread():
        assert _blas_threads() == [1] * len(before)
        # products still right inside it
        a = np.random.default_rng(0).normal(size=(1024, 3))
        np.testing.assert_allclose(a @ a.T[:, :5], np.einsum("ij,kj->ik", a, a[:5]),
                                   atol=1e-12)
    assert _blas_threads() == before


def test_without_threadpoolctl_the_context_does_nothing_and_says_so(monkeypatch, caplog) -> None:
    import sys

    from gpv_pose_core.model import hardware

    hardware._blas_controller.cache_clear()
    monkeypatch.setitem(sys.modules, "threadpoolctl", None)  # import threadpoolctl fails
    try:
        with caplog.at_level("WARNING", logger="gpv_pose"):
            with numpy_blas_on_calling_thread():
                assert (np.ones((3, 3)) @ np.ones((3, 3)))[0, 0] == 3.0
        assert "threadpoolctl is not installed" in caplog.text
    finally:
        hardware._blas_controller.cache_clear()  # the next use finds threadpoolctl again
