"""annmpc: ANN-based MPC of a three-phase inverter with LC filter."""
import os

__version__ = "0.1.0"


def single_threaded_blas() -> bool:
    """Default OPENBLAS_NUM_THREADS to 1 for this process and its workers (the commands and the
    benchmark call it before numpy loads; a value the user set wins).

    annmpc's numpy and scipy work is on tiny matrices (2x2 to 8x8, and stacks of them), which
    OpenBLAS computes on one thread anyway; its thread pool only costs start-up and, with the
    dataset's worker processes, oversubscribes the cores: `annmpc dataset` on 2 cores took
    5.8-6.7 s with the pool and 4.4-5.0 s without. torch (training) has its own threads.
    Returns whether it set the value (False: the user's, or this process's earlier call).
    """
    if "OPENBLAS_NUM_THREADS" in os.environ:
        return False
    os.environ["OPENBLAS_NUM_THREADS"] = "1"
    return True
