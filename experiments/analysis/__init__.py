"""What the trials mean: statistics, the report beside the paper's numbers, figures, video."""
