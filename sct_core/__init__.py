"""sct_core: Sample, Crop, Track."""

import os

# CPU tensors of 2 MB and more on transparent huge pages (PyTorch's opt-in, read at the first such allocation):
# the pseudo-GT and the network allocate tens of MB per step, and faulting those in 4 kB pages costs a tenth of a
# tiny training step on a 2-core CPU (BENCHMARKS.md). THP_MEM_ALLOC_ENABLE=0 in the environment keeps 4 kB pages.
os.environ.setdefault("THP_MEM_ALLOC_ENABLE", "1")
