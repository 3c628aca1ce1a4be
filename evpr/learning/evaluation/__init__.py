"""Evaluation: Recall@N with a 35 m radius, the paper's Tables II and III (Sec. IV)."""
