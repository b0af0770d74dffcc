"""`sam3d review`: correct a store's supervision by hand (an edits file), in a browser or as TOML."""
