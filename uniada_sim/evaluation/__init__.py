"""Measuring attacks: offline ME / SR, online injection, the closed-loop evaluator and its report."""
