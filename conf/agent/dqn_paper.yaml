# docs/paper.md's DQN table: every key keeps its default (lcbench/config.py, AgentConfig).
