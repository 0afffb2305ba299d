# For smoke runs: the paper's network and update, small memories, quick exploration decay.
memory_size: 2000
epsilon:
  decay: 0.99
