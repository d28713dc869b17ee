"""The FeudalNav agent (inference loop) behind the registry name `feudalnav`."""
