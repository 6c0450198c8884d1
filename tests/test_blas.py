"""scanmap.blas: the BLAS pools of numpy, SciPy and OpenCV at one thread inside the block, as before after it."""
import numpy as np


def test_every_blas_pool_has_one_thread_inside_and_its_own_count_after():
    import cv2  # noqa: F401
    import scipy.linalg  # noqa: F401
    from threadpoolctl import threadpool_info, threadpool_limits

    from scanmap.blas import one_blas_thread

    def pools():
        return {d["filepath"]: d["num_threads"] for d in threadpool_info() if d["user_api"] == "blas"}

    with threadpool_limits(limits=2, user_api="blas"):     # as on a 2-core machine without OMP_NUM_THREADS
        before = pools()
        with one_blas_thread():
            inside = pools()
            a = np.arange(12.0).reshape(4, 3)
            assert np.array_equal(a @ np.eye(3), a)
        assert pools() == before
    # numpy's, SciPy's and OpenCV's own OpenBLAS (three libraries in the pip wheels)
    assert len(inside) >= 2 and set(inside.values()) == {1} and set(before.values()) == {2}
