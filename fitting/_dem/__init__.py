"""DEM engines: a replica of their contact law, the export of fitted materials to it."""
