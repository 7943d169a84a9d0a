"""Closed-loop benchmark of the paper's scenarios: ``python benchmarks/run.py [--solvers ...]``.

Prints one table (solve time per step, loop wall time, real-time factor, iterations,
fallbacks, final error, minimum clearance, speed-up over ipopt in the same run).
"""

import sys

from coopmpc.bench import main

if __name__ == "__main__":
    sys.exit(main(sys.argv[1:]))
