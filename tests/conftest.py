import os

# Set before torch is imported: one thread per test worker (pytest-xdist runs one worker per core);
# on two cores that is faster than two workers each fighting over two threads.
os.environ.setdefault("OMP_NUM_THREADS", "1")
os.environ.setdefault("HF_HUB_OFFLINE", "1")

import torch  # noqa: E402

torch.set_num_threads(int(os.environ["OMP_NUM_THREADS"]))
