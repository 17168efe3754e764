"""Tables from episodes: statistics, summaries, costs and energy, the fleet planner, offline replay."""
