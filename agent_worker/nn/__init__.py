"""Networks of FeudalNav, written on plain torch (no torchvision)."""
