"""House data files: schema, loader, procedural generator."""

from sim_worker.house.schema import House, HouseFormatError, load_house, parse_house, save_house

__all__ = ["House", "HouseFormatError", "load_house", "parse_house", "save_house"]
