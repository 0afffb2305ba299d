"""Safety layer: the rule filter that vets the agent's lane changes."""

from lcbench.safety.rule_filter import RuleFilter

__all__ = ["RuleFilter"]
