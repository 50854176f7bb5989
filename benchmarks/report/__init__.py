"""Reporting: leaderboard, summary tables, plots and figures, videos, Minari export."""
