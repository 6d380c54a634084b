//! Canonical, length-prefixed, type-tagged hashing for cache keys.
//!
//! Every field is written as a one-byte type tag followed by a fixed-width value or a
//! length and the bytes, so two different sequences of fields can never encode to the
//! same bytes ("ab"+"c" and "a"+"bc" differ). Floats are hashed by their bits; tables by
//! sorted keys; nested values in full.

use std::io::Read;
use std::path::Path;

/// A blake3 hasher that only accepts tagged fields.
pub struct KeyHasher(blake3::Hasher);

const T_STR: u8 = 1;
const T_U64: u8 = 2;
const T_I64: u8 = 3;
const T_F64: u8 = 4;
const T_BOOL: u8 = 5;
const T_BYTES: u8 = 6;
const T_ARRAY: u8 = 7;
const T_TABLE: u8 = 8;
const T_DATETIME: u8 = 9;
const T_DOMAIN: u8 = 10;

impl KeyHasher {
    /// A hasher for one purpose; the domain string separates key families.
    pub fn new(domain: &str) -> KeyHasher {
        let mut h = KeyHasher(blake3::Hasher::new());
        h.tagged(T_DOMAIN, domain.as_bytes());
        h
    }

    fn tagged(&mut self, tag: u8, bytes: &[u8]) {
        self.0.update(&[tag]);
        self.0.update(&(bytes.len() as u64).to_le_bytes());
        self.0.update(bytes);
    }

    /// A string.
    pub fn str(&mut self, s: &str) {
        self.tagged(T_STR, s.as_bytes());
    }

    /// Raw bytes.
    pub fn bytes(&mut self, b: &[u8]) {
        self.tagged(T_BYTES, b);
    }

    /// An unsigned integer.
    pub fn u64(&mut self, v: u64) {
        self.0.update(&[T_U64]);
        self.0.update(&v.to_le_bytes());
    }

    /// A length or count.
    pub fn usize(&mut self, v: usize) {
        self.u64(v as u64);
    }

    /// A TOML value, recursively, in canonical form.
    pub fn value(&mut self, v: &toml::Value) {
        match v {
            toml::Value::String(s) => self.str(s),
            toml::Value::Integer(i) => {
                self.0.update(&[T_I64]);
                self.0.update(&i.to_le_bytes());
            }
            toml::Value::Float(f) => {
                self.0.update(&[T_F64]);
                // -0.0 and 0.0 are the same parameter value.
                let f = if *f == 0.0 { 0.0 } else { *f };
                self.0.update(&f.to_bits().to_le_bytes());
            }
            toml::Value::Boolean(b) => {
                self.0.update(&[T_BOOL, u8::from(*b)]);
            }
            toml::Value::Datetime(d) => self.tagged(T_DATETIME, d.to_string().as_bytes()),
            toml::Value::Array(a) => {
                self.0.update(&[T_ARRAY]);
                self.0.update(&(a.len() as u64).to_le_bytes());
                for x in a {
                    self.value(x);
                }
            }
            toml::Value::Table(t) => {
                self.0.update(&[T_TABLE]);
                self.0.update(&(t.len() as u64).to_le_bytes());
                let mut keys: Vec<&String> = t.keys().collect();
                keys.sort();
                for k in keys {
                    self.str(k);
                    self.value(&t[k]);
                }
            }
        }
    }

    /// The hash as 64 hex digits.
    pub fn finish_hex(&self) -> String {
        self.0.finalize().to_hex().to_string()
    }
}

/// Content hash of a file, or of a folder (every file below it, by sorted relative
/// path, each path and content hashed). Symlinks are followed.
pub fn hash_path(path: &Path) -> std::io::Result<String> {
    let mut h = KeyHasher::new("path-content");
    if path.is_dir() {
        let mut files = Vec::new();
        collect_files(path, path, &mut files)?;
        files.sort();
        h.usize(files.len());
        for rel in files {
            h.str(&rel);
            h.str(&hash_file(&path.join(&rel))?);
        }
    } else {
        h.str(&hash_file(path)?);
    }
    Ok(h.finish_hex())
}

fn collect_files(root: &Path, dir: &Path, out: &mut Vec<String>) -> std::io::Result<()> {
    for entry in std::fs::read_dir(dir)? {
        let entry = entry?;
        let p = entry.path();
        let name = entry.file_name();
        // Hidden files and folders (e.g. .faceflow, .DS_Store) are not data.
        if name.to_string_lossy().starts_with('.') {
            continue;
        }
        if p.is_dir() {
            collect_files(root, &p, out)?;
        } else {
            let rel = p.strip_prefix(root).unwrap_or(&p);
            out.push(rel.to_string_lossy().replace('\\', "/"));
        }
    }
    Ok(())
}

/// blake3 of a file's bytes, as hex.
pub fn hash_file(path: &Path) -> std::io::Result<String> {
    let mut f = std::fs::File::open(path)?;
    let mut h = blake3::Hasher::new();
    let mut buf = vec![0u8; 1 << 16];
    loop {
        let n = f.read(&mut buf)?;
        if n == 0 {
            break;
        }
        h.update(&buf[..n]);
    }
    Ok(h.finalize().to_hex().to_string())
}

/// Size and modification time (ns since the epoch) of a file.
pub fn file_stat(path: &Path) -> Option<(u64, u128)> {
    let m = std::fs::metadata(path).ok()?;
    let t = m.modified().ok()?.duration_since(std::time::UNIX_EPOCH).ok()?.as_nanos();
    Some((m.len(), t))
}

/// Writes a small file atomically: a temporary file beside it, then a rename.
pub fn write_atomic(path: &Path, text: &str) -> std::io::Result<()> {
    static UNIQUE: std::sync::atomic::AtomicU64 = std::sync::atomic::AtomicU64::new(0);
    let dir = path.parent().ok_or_else(|| std::io::Error::other("no parent folder"))?;
    std::fs::create_dir_all(dir)?;
    let n = UNIQUE.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("file");
    let tmp = dir.join(format!(".{}.{n}.{name}", std::process::id()));
    std::fs::write(&tmp, text)?;
    std::fs::rename(&tmp, path).inspect_err(|_| {
        let _ = std::fs::remove_file(&tmp);
    })
}

/// Notes, in `note`, each file's size and modification time: after its checksum was
/// found (or made) right, so that [`stat_note_holds`] can later vouch for it without
/// reading it. Best effort: a file that cannot be stat'ed leaves no note.
pub fn write_stat_note(note: &Path, files: &[&Path]) {
    let mut text = String::new();
    for f in files {
        let Some((len, t)) = file_stat(f) else {
            return;
        };
        text.push_str(&format!("{len} {t}\t{}\n", f.display()));
    }
    let _ = write_atomic(note, &text);
}

/// Waits (at most about 0.2 s) until a file written now would get a modification time
/// later than every file in `files`, probing the file system's own clock with the
/// scratch file `probe` (removed afterwards). Then a note written after it vouches for
/// `files` at once (see [`stat_note_holds`]) instead of after their next full read.
pub fn wait_until_after(probe: &Path, files: &[&Path]) {
    let Some(newest) = files.iter().filter_map(|f| file_stat(f)).map(|(_, t)| t).max() else {
        return;
    };
    if let Some(dir) = probe.parent() {
        let _ = std::fs::create_dir_all(dir);
    }
    for _ in 0..200 {
        if std::fs::write(probe, b"").is_err() {
            return;
        }
        match file_stat(probe) {
            Some((_, t)) if t > newest => break,
            Some(_) => std::thread::sleep(std::time::Duration::from_millis(1)),
            None => break,
        }
    }
    let _ = std::fs::remove_file(probe);
}

/// Whether every file still has the size and modification time `note` records and is
/// strictly older than the note. The second condition is git's rule against racy
/// timestamps: a file changed in the same clock tick as the note, with the same size,
/// would otherwise pass unseen. This is how make and rsync judge a file unchanged.
pub fn stat_note_holds(note: &Path, files: &[&Path]) -> bool {
    let (Ok(text), Some((_, note_t))) = (std::fs::read_to_string(note), file_stat(note)) else {
        return false;
    };
    let lines: Vec<&str> = text.lines().collect();
    lines.len() == files.len()
        && files.iter().zip(&lines).all(|(f, l)| {
            file_stat(f).is_some_and(|(len, t)| t < note_t && *l == format!("{len} {t}\t{}", f.display()))
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn h(f: impl FnOnce(&mut KeyHasher)) -> String {
        let mut k = KeyHasher::new("t");
        f(&mut k);
        k.finish_hex()
    }

    #[test]
    fn concatenation_is_unambiguous() {
        assert_ne!(
            h(|k| {
                k.str("ab");
                k.str("c")
            }),
            h(|k| {
                k.str("a");
                k.str("bc")
            })
        );
    }

    #[test]
    fn types_are_tagged() {
        assert_ne!(h(|k| k.value(&toml::Value::Integer(1))), h(|k| k.value(&toml::Value::Float(1.0))));
        assert_ne!(h(|k| k.value(&toml::Value::String("1".into()))), h(|k| k.value(&toml::Value::Integer(1))));
    }

    #[test]
    fn nested_tables_hash_in_full_and_in_key_order() {
        let a: toml::Value =
            toml::from_str::<toml::Table>("x = { y = { z = [1, 2, { w = 3 }] }, a = 1 }").unwrap().into();
        let b: toml::Value =
            toml::from_str::<toml::Table>("x = { a = 1, y = { z = [1, 2, { w = 3 }] } }").unwrap().into();
        let c: toml::Value =
            toml::from_str::<toml::Table>("x = { a = 1, y = { z = [1, 2, { w = 4 }] } }").unwrap().into();
        assert_eq!(h(|k| k.value(&a)), h(|k| k.value(&b)));
        assert_ne!(h(|k| k.value(&a)), h(|k| k.value(&c)));
    }

    #[test]
    fn a_note_written_after_waiting_vouches_for_fresh_files_at_once() {
        let dir = std::env::temp_dir().join(format!("faceflow-hash-tick-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for round in 0..20 {
            let f = dir.join(format!("f{round}"));
            std::fs::write(&f, b"data").unwrap();
            wait_until_after(&dir.join(".tick"), &[&f]);
            assert!(!dir.join(".tick").exists(), "the probe is removed");
            let note = dir.join(format!("n{round}"));
            write_stat_note(&note, &[&f]);
            assert!(stat_note_holds(&note, &[&f]), "round {round}: the note is racy");
            // A later change of the file, same size, is still seen.
            std::thread::sleep(std::time::Duration::from_millis(20));
            std::fs::write(&f, b"DATA").unwrap();
            assert!(!stat_note_holds(&note, &[&f]), "round {round}: a changed file passed");
        }
        let _ = std::fs::remove_dir_all(&dir);
    }

    #[test]
    fn floats_hash_by_bits() {
        assert_ne!(h(|k| k.value(&toml::Value::Float(0.1 + 0.2))), h(|k| k.value(&toml::Value::Float(0.3))));
    }
}
