"""The benchmarks (`python -m bench.<name>`): each prints a table and writes JSON to bench/results/.

Every bench runs with one BLAS thread, as the agent does: set here, before any bench loads numpy.
"""

from agent.core.blas import one_blas_thread

one_blas_thread()
