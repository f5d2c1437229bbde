"""What a run leaves behind: the per-seed and overall summaries and the table (``summary``), the
resumable result files (``store``), the paired comparison of two runs (``compare``), the search's
cost per iteration (``cost_history``) and the episode videos and frame strips (``video``).
"""
