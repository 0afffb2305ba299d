# PAPER.md's DQN table.
lr: 0.00025
gamma: 0.9
batch_size: 16              # 8 lane-change + 8 keep-lane transitions with two memories
two_memories: true          # false: one uniform buffer of memory_size
memory_size: 20000          # per memory
target_update_every: 10     # hard target copy every 10 updates (one update per decision)
epsilon:
  schedule: report          # report: 1.0 x 0.99985 per update, floor 0.03; staged: code's floors
  start: 1.0
  decay: 0.99985
  floor: 0.03
  staged_floors: [[40.0, 0.3], [70.0, 0.1]]   # (until episode, floor) for schedule=staged
