"""The api room: FastAPI app, scheduler, dashboard. Never imports torch, pybullet or the workers."""
