<library path="lib/libsofttrack_nodelets"></library>
