"""rtrate's configuration: one YAML file validated once into frozen objects.

``model`` holds the frozen config objects and the loader, ``schema`` the strict reading
of YAML mappings (key paths in every error) that the simulator's scenarios use too.
"""
