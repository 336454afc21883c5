"""Examples built on the library, not part of it: the demo (:mod:`.demo`: the paper's
blob scenes, the CT stent, scattered samples) and its contact sheet (:mod:`.contact_sheet`)."""
