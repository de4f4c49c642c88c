"""Stop 35's 40-episode policy scores on Hopper-friction-2.0 from the committed run records.

    python3 docs/results/heldout_stop35.py

The same layout as stop 34's (`heldout_stop34.py`): each run's own 10 episodes and 10 more for
each of env seeds 1, 2, 3.
"""

import os

from heldout_stop34 import HERE, RUNS, print_scores

if __name__ == "__main__":
    print_scores(os.path.join(HERE, "runs_avx2zen3_stop35", "Hopper-friction-2.0"), RUNS, low=11)
