"""Bird's-eye-view renders of logged scenes and closed-loop rollouts (the paper's appendix "Data
Visualization and Processing")."""
