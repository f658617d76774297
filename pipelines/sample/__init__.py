"""Sample datasets in the official Lyft Level 5 and nuPlan release formats, from one simulated city."""
