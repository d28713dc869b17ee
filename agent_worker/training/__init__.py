"""Training: every FeudalNav network and the BC baseline from demonstrations, resumable stage by stage, and its report."""
