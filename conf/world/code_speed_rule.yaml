# @package _global_
# The published code's ego speed rule alone (target lane only, centre to centre, hold, 1 s lag).
world_name: code_speed_rule
env:
  ego_speed_rule: original_code
