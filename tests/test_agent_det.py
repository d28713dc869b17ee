import numpy as np

from services.det_rule import det_action
from services.nav_types import Action

W, H = 160, 120
FAR = np.full((H, W), 5.0, np.float32)


def test_turns_toward_an_off_centre_click():
    assert det_action((10, 40), FAR, W, H) == Action.TURN_LEFT
    assert det_action((150, 40), FAR, W, H) == Action.TURN_RIGHT
    # just inside the W/10 band: no turn
    assert det_action((W / 2 + W / 10 - 1, 40), FAR, W, H) == Action.MOVE_FORWARD


def test_forward_unless_click_low_or_obstacle():
    assert det_action((80, 40), FAR, W, H) == Action.MOVE_FORWARD
    assert det_action((78, 0.7 * H), FAR, W, H) == Action.TURN_LEFT
    near = FAR.copy()
    near[int(0.3 * H):, int(0.3 * W):int(0.6 * W)] = 0.3
    assert det_action((82, 40), near, W, H) == Action.TURN_RIGHT
    # depth at another resolution than the click's image is fine
    assert det_action((80, 40), np.full((12, 16), 5.0, np.float32), W, H) == Action.MOVE_FORWARD
