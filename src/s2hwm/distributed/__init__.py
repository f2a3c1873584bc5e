"""Running many training runs: the Ray sweep runner (`s2hwm sweep`)."""
