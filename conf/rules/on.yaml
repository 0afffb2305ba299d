# @package env.rules
# The rule filter (docs/paper.md): 2 s horizon of 100 points, cancel a change closer than 8 m.
enabled: true
