"""Files people bring (OBJ + MTL, glTF 2.0) -> Mitsuba scene dictionaries."""
