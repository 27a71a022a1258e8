"""MCAP rosbag2 bags: a fault-tolerant reader for replay and a writer for recording.

Writing goes through rosbags (``Writer(path, version=9, storage_plugin=StoragePlugin.MCAP)``,
the rosbag2 Jazzy layout: a folder with ``metadata.yaml`` and ``<name>.mcap``), wrapped by
:class:`BagWriter` (topics added on the fly, periodic :meth:`BagWriter.flush`).

Reading for replay uses :class:`BagReader`, a small sequential MCAP parser written for damaged
files (rosbags' ``Reader`` refuses a bag without ``metadata.yaml`` or with a broken footer):

* it reads a bag folder (files from ``metadata.yaml``, else every ``*.mcap``) or one ``.mcap``;
* messages come in file order of chunks and in log-time order inside a chunk (as rosbags'
  ``Reader`` yields them whenever chunk time ranges do not overlap, which holds for bags
  written in time order: rosbag2 and :class:`BagWriter` do);
* every structural problem becomes a :class:`BagIssue` naming the file, the byte offset and the
  index of the first affected message, and reading goes on with the next intact record: a
  truncated file yields every complete message record, including those of a cut-off chunk
  (uncompressed, zstd or lz4); a corrupt chunk yields the messages before the bad record and
  reading resumes at the next chunk (found from the summary's chunk index, or by searching for
  the next well-formed chunk header); chunk CRCs are verified when the writer set them;
* message counts of ``metadata.yaml`` / the MCAP statistics are compared with what was read,
  so lost messages are reported even when their bytes vanished without a trace.

Payload bytes are opaque CDR: damage inside a message's payload that leaves the record
structure intact is only detected through a chunk CRC (rosbags writes none).

Modules: :mod:`~geocond_ros.bag.codec` (MCAP record layout, the record types and parsing helpers,
:class:`BagError` / :class:`BagIssue` / :class:`BagTopic` / :class:`BagMessage`),
:mod:`~geocond_ros.bag.reader` (:class:`BagReader`, :func:`mcap_files`, :func:`read_messages`),
:mod:`~geocond_ros.bag.writer` (:class:`BagWriter`, :func:`write_bag`); the public names are
re-exported here (``from geocond_ros.bag import BagReader``).
"""

from geocond_ros.bag.codec import MCAP_MAGIC, BagError, BagIssue, BagMessage, BagTopic
from geocond_ros.bag.reader import BagReader, mcap_files, read_messages
from geocond_ros.bag.writer import BagWriter, write_bag

__all__ = [
    "BagError",
    "BagIssue",
    "BagMessage",
    "BagTopic",
    "BagReader",
    "BagWriter",
    "mcap_files",
    "read_messages",
    "write_bag",
    "MCAP_MAGIC",
]
