"""Reading flights: manifest CSVs, GPS-tagged image folders, image decoding."""
