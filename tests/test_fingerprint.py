"""The dataset fingerprint in every cache key follows the files' content, not where or when
they were copied (bnsae.data.cornell.root_fingerprint)."""
import os
import shutil

from bnsae.data.cornell import file_sha256, root_fingerprint


def _touch(path):
    """Move a file's modification time on by a second: a rewrite inside the file system's timestamp
    granularity with the same size is the one edit the per-process memo cannot see."""
    t = os.stat(path).st_mtime_ns + 1_000_000_000
    os.utime(path, ns=(t, t))


def _root(path):
    (path / "01").mkdir(parents=True)
    (path / "01" / "pcd0100r.png").write_bytes(bytes(range(256)) * 4)
    (path / "01" / "pcd0100cpos.txt").write_text("1 2\n3 4\n5 6\n7 8\n")
    (path / "z.txt").write_text("100 0 mug\n")
    return path


def test_a_copy_with_new_times_keeps_the_fingerprint_and_a_changed_byte_does_not(tmp_path):
    a = _root(tmp_path / "a")
    b = tmp_path / "b"
    shutil.copytree(a, b, copy_function=shutil.copy)            # same bytes, new modification times
    later = os.stat(a / "z.txt").st_mtime_ns + 5_000_000_000
    os.utime(b / "z.txt", ns=(later, later))
    assert os.stat(b / "z.txt").st_mtime_ns != os.stat(a / "z.txt").st_mtime_ns
    assert root_fingerprint(a) == root_fingerprint(b)
    raw = bytearray((b / "01" / "pcd0100r.png").read_bytes())
    raw[100] ^= 1
    (b / "01" / "pcd0100r.png").write_bytes(bytes(raw))          # same size, one bit
    _touch(b / "01" / "pcd0100r.png")
    assert root_fingerprint(a) != root_fingerprint(b)
    (b / "01" / "pcd0100r.png").write_bytes((a / "01" / "pcd0100r.png").read_bytes())
    _touch(b / "01" / "pcd0100r.png")
    assert root_fingerprint(a) == root_fingerprint(b)
    (b / "01" / "pcd0100cpos.txt").rename(b / "01" / "pcd0101cpos.txt")     # a renamed file
    assert root_fingerprint(a) != root_fingerprint(b)


def test_file_digest_is_the_sha256_of_the_bytes(tmp_path):
    import hashlib
    p = tmp_path / "f.bin"
    p.write_bytes(b"abc")
    assert file_sha256(p) == hashlib.sha256(b"abc").hexdigest()
    p.write_bytes(b"abcd")                                        # new size: read again
    assert file_sha256(p) == hashlib.sha256(b"abcd").hexdigest()
