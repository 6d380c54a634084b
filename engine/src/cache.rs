//! The content-addressed store of node outputs.
//!
//! Layout under the cache folder:
//!
//! ```text
//! entries/<first two hex digits>/<key>/manifest.json   what the entry holds, checksums
//! entries/<first two hex digits>/<key>/<port>.arrow    one Arrow IPC file per output port
//! tmp/<unique>/                                        entries being written
//! locks/<key>.lock                                     advisory locks (one computation per key)
//! ```
//!
//! An entry is written in full under `tmp/`, every file fsynced, then renamed into
//! place in one step, so a reader sees either no entry or a whole one, even if the
//! writer is killed. Every file's blake3 is in the manifest and is checked on every
//! read; an entry that fails the check is reported, removed and recomputed. Several
//! processes (on several machines, over a shared filesystem with working `flock`) may
//! share one cache folder: the lock makes them compute each key once, and the rename
//! makes a lost race harmless.

use std::collections::BTreeMap;
use std::fs::{self, File};
use std::io::{self, Write};
use std::path::{Path, PathBuf};
use std::sync::atomic::{AtomicU64, Ordering};
use std::sync::Arc;
use std::time::{SystemTime, UNIX_EPOCH};

use arrow_array::RecordBatch;
use serde::{Deserialize, Serialize};

/// One output port to store: name, table, and per-subject digests.
pub type PortData<'a> = (String, &'a RecordBatch, Option<BTreeMap<String, String>>);

/// Version of the entry layout; part of every key.
pub const FORMAT: u32 = 1;

/// What an entry holds.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct Manifest {
    /// Entry layout version.
    pub format: u32,
    /// The key (hex).
    pub key: String,
    /// The op that computed it.
    pub op: String,
    /// The node id it was computed for (informational: keys do not depend on it).
    pub node: String,
    /// The subject, for per-subject entries.
    pub partition: Option<String>,
    /// Output ports.
    pub ports: BTreeMap<String, PortEntry>,
    /// When it was written (seconds since the Unix epoch).
    pub created_unix: u64,
    /// How long the computation took.
    pub compute_ms: u64,
}

/// One stored output port.
#[derive(Debug, Clone, Serialize, Deserialize, PartialEq)]
pub struct PortEntry {
    /// File name inside the entry folder.
    pub file: String,
    /// blake3 of the file, hex.
    pub blake3: String,
    /// Rows in the table.
    pub rows: u64,
    /// File size in bytes.
    pub bytes: u64,
    /// For tables with a `subject` column: a digest of each subject's rows.
    pub partitions: Option<BTreeMap<String, String>>,
}

/// Errors of the store. Each names the entry or file involved.
#[derive(Debug, thiserror::Error)]
pub enum CacheError {
    /// Filesystem trouble (disk full, permissions), with the path.
    #[error("cache: {path}: {source}")]
    Io {
        /// The file or folder.
        path: PathBuf,
        /// The underlying error.
        source: io::Error,
    },
    /// An entry that fails its checksum or cannot be decoded.
    #[error("cache entry {key} is corrupt: {reason}")]
    Corrupt {
        /// Entry key.
        key: String,
        /// What is wrong.
        reason: String,
    },
}

fn io_err(path: &Path) -> impl FnOnce(io::Error) -> CacheError + '_ {
    move |source| CacheError::Io { path: path.to_path_buf(), source }
}

/// Outcome of looking a key up.
#[derive(Debug)]
pub enum Lookup {
    /// A whole, verified entry.
    Hit(Manifest),
    /// No entry.
    Miss,
    /// There was an entry but it failed verification; it has been removed.
    Corrupt(String),
}

/// Something that can fail a write on purpose (tests of full disks).
pub type WriteHook = Arc<dyn Fn(&Path) -> io::Result<()> + Send + Sync>;

/// A cache folder.
#[derive(Clone)]
pub struct Cache {
    root: PathBuf,
    write_hook: Option<WriteHook>,
}

static UNIQUE: AtomicU64 = AtomicU64::new(0);

impl Cache {
    /// Opens (creating if needed) a cache folder.
    pub fn open(root: &Path) -> Result<Cache, CacheError> {
        for sub in ["entries", "tmp", "locks", "verified"] {
            let p = root.join(sub);
            fs::create_dir_all(&p).map_err(io_err(&p))?;
        }
        Ok(Cache { root: root.to_path_buf(), write_hook: None })
    }

    /// Installs a hook called before every file write (used to inject write errors).
    pub fn with_write_hook(mut self, hook: WriteHook) -> Cache {
        self.write_hook = Some(hook);
        self
    }

    /// The cache folder.
    pub fn root(&self) -> &Path {
        &self.root
    }

    /// The folder of an entry.
    pub fn entry_dir(&self, key: &str) -> PathBuf {
        self.root.join("entries").join(&key[..2.min(key.len())]).join(key)
    }

    /// Looks up and verifies an entry: reads every file once to check its checksum,
    /// unless every file still has the size and modification time it had when its
    /// checksum last matched here (then nothing is read; [`Cache::load`] checks the
    /// checksum of what it reads anyway).
    pub fn lookup(&self, key: &str) -> Lookup {
        let dir = self.entry_dir(key);
        let mpath = dir.join("manifest.json");
        let text = match fs::read(&mpath) {
            Ok(t) => t,
            Err(e) if e.kind() == io::ErrorKind::NotFound => return Lookup::Miss,
            Err(e) => return self.corrupt(key, format!("cannot read manifest: {e}")),
        };
        let m: Manifest = match serde_json::from_slice(&text) {
            Ok(m) => m,
            Err(e) => return self.corrupt(key, format!("unreadable manifest: {e}")),
        };
        if m.key != key || m.format != FORMAT {
            return self.corrupt(key, "manifest names another key or format".into());
        }
        let files: Vec<PathBuf> = m.ports.values().map(|pe| dir.join(&pe.file)).collect();
        let files: Vec<&Path> = files.iter().map(PathBuf::as_path).collect();
        if crate::hash::stat_note_holds(&self.memo_path(key), &files) {
            return Lookup::Hit(m);
        }
        for (port, pe) in &m.ports {
            let p = dir.join(&pe.file);
            match crate::hash::hash_file(&p) {
                Ok(h) if h == pe.blake3 => {}
                Ok(_) => return self.corrupt(key, format!("checksum mismatch in port `{port}` ({})", p.display())),
                Err(e) => return self.corrupt(key, format!("cannot read port `{port}`: {e}")),
            }
        }
        crate::hash::write_stat_note(&self.memo_path(key), &files);
        Lookup::Hit(m)
    }

    /// Where the note of an entry's verified files lives (size and modification time of
    /// each port file when its checksum last matched; see [`crate::hash::stat_note_holds`]).
    fn memo_path(&self, key: &str) -> PathBuf {
        self.root.join("verified").join(key)
    }

    /// Forgets that an entry was verified (its next lookup reads every file again).
    pub fn forget_verified(&self, key: &str) {
        let _ = fs::remove_file(self.memo_path(key));
    }

    /// Reads an entry's manifest without reading its files (their checksums are
    /// verified when a port is loaded, [`Cache::load`]); `None` when there is no entry.
    /// A Slurm task uses it for its inputs' entries, which the coordinator verified.
    pub fn manifest(&self, key: &str) -> Result<Option<Manifest>, CacheError> {
        let mpath = self.entry_dir(key).join("manifest.json");
        let text = match fs::read(&mpath) {
            Ok(t) => t,
            Err(e) if e.kind() == io::ErrorKind::NotFound => return Ok(None),
            Err(e) => return Err(CacheError::Io { path: mpath, source: e }),
        };
        let m: Manifest = serde_json::from_slice(&text)
            .map_err(|e| CacheError::Corrupt { key: key.to_string(), reason: format!("unreadable manifest: {e}") })?;
        if m.key != key || m.format != FORMAT {
            return Err(CacheError::Corrupt {
                key: key.to_string(),
                reason: "manifest names another key or format".into(),
            });
        }
        Ok(Some(m))
    }

    fn corrupt(&self, key: &str, reason: String) -> Lookup {
        self.remove(key);
        Lookup::Corrupt(reason)
    }

    /// Removes an entry (moving it aside first so readers never see half of it).
    pub fn remove(&self, key: &str) {
        self.forget_verified(key);
        let dir = self.entry_dir(key);
        let aside = self.unique_tmp("trash");
        if fs::rename(&dir, &aside).is_ok() {
            let _ = fs::remove_dir_all(&aside);
        }
    }

    /// Reads one port of an entry, verifying its checksum.
    pub fn load(&self, m: &Manifest, port: &str) -> Result<RecordBatch, CacheError> {
        let pe = m
            .ports
            .get(port)
            .ok_or_else(|| CacheError::Corrupt { key: m.key.clone(), reason: format!("no port `{port}` in entry") })?;
        let p = self.entry_dir(&m.key).join(&pe.file);
        let bytes = fs::read(&p).map_err(io_err(&p))?;
        if blake3::hash(&bytes).to_hex().as_str() != pe.blake3 {
            // Proven damaged: drop the entry (and its note), so that a rerun
            // recomputes it instead of trusting it again.
            self.remove(&m.key);
            return Err(CacheError::Corrupt {
                key: m.key.clone(),
                reason: format!("checksum mismatch in {}", p.display()),
            });
        }
        crate::table::read_ipc_bytes(&bytes)
            .map_err(|e| CacheError::Corrupt { key: m.key.clone(), reason: format!("{}: {e}", p.display()) })
    }

    fn unique_tmp(&self, what: &str) -> PathBuf {
        let n = UNIQUE.fetch_add(1, Ordering::Relaxed);
        let t = SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_nanos()).unwrap_or(0);
        self.root.join("tmp").join(format!("{what}-{}-{t}-{n}", std::process::id()))
    }

    /// Writes an entry atomically. Returns the manifest of the entry now in place
    /// (ours, or an identical one another process put there first).
    #[allow(clippy::too_many_arguments)]
    pub fn store(
        &self,
        key: &str,
        op: &str,
        node: &str,
        partition: Option<&str>,
        ports: &[PortData<'_>],
        compute_ms: u64,
    ) -> Result<Manifest, CacheError> {
        let tmp = self.unique_tmp("entry");
        fs::create_dir_all(&tmp).map_err(io_err(&tmp))?;
        let result = self.write_entry(&tmp, key, op, node, partition, ports, compute_ms);
        let m = match result {
            Ok(m) => m,
            Err(e) => {
                let _ = fs::remove_dir_all(&tmp);
                return Err(e);
            }
        };
        // The note written after the rename vouches for the files only if they are
        // strictly older than it (racy timestamps, see `stat_note_holds`). Files are
        // stamped with the kernel's coarse clock, so a small entry written in the
        // same tick as its note would be read again in full on the next lookup
        // (2.3 s of hashing on the first rerun of paper.toml). Nobody else can touch
        // the files while they sit in our private tmp/ folder, so waiting here for
        // the clock to pass them costs at most a tick and weakens nothing.
        let files: Vec<PathBuf> = m.ports.values().map(|pe| tmp.join(&pe.file)).collect();
        crate::hash::wait_until_after(&tmp.join(".tick"), &files.iter().map(PathBuf::as_path).collect::<Vec<_>>());
        let dst = self.entry_dir(key);
        let parent = dst.parent().expect("entry dirs have parents");
        fs::create_dir_all(parent).map_err(io_err(parent))?;
        if dst.exists() && !dst.join("manifest.json").exists() {
            // Debris of an entry that was never completed (or was damaged): set it aside.
            self.remove(key);
        }
        match fs::rename(&tmp, &dst) {
            Ok(()) => {
                if let Ok(d) = File::open(parent) {
                    let _ = d.sync_all();
                }
                // The files were just written and fsynced with these checksums.
                let files: Vec<PathBuf> = m.ports.values().map(|pe| dst.join(&pe.file)).collect();
                crate::hash::write_stat_note(
                    &self.memo_path(key),
                    &files.iter().map(PathBuf::as_path).collect::<Vec<_>>(),
                );
                Ok(m)
            }
            Err(_) if dst.join("manifest.json").exists() => {
                // Another process stored the same key first; keep theirs.
                let _ = fs::remove_dir_all(&tmp);
                match self.lookup(key) {
                    Lookup::Hit(m) => Ok(m),
                    _ => Err(CacheError::Corrupt {
                        key: key.into(),
                        reason: "entry written concurrently failed verification".into(),
                    }),
                }
            }
            Err(e) => {
                let _ = fs::remove_dir_all(&tmp);
                Err(CacheError::Io { path: dst, source: e })
            }
        }
    }

    #[allow(clippy::too_many_arguments)]
    fn write_entry(
        &self,
        tmp: &Path,
        key: &str,
        op: &str,
        node: &str,
        partition: Option<&str>,
        ports: &[PortData<'_>],
        compute_ms: u64,
    ) -> Result<Manifest, CacheError> {
        let mut entries = BTreeMap::new();
        for (i, (port, batch, parts)) in ports.iter().enumerate() {
            let file = format!("{i:02}-{}.arrow", sanitize(port));
            let p = tmp.join(&file);
            let bytes = crate::table::ipc_bytes(batch)
                .map_err(|e| CacheError::Io { path: p.clone(), source: io::Error::other(e.to_string()) })?;
            self.write_file(&p, &bytes)?;
            entries.insert(
                port.clone(),
                PortEntry {
                    file,
                    blake3: blake3::hash(&bytes).to_hex().to_string(),
                    rows: batch.num_rows() as u64,
                    bytes: bytes.len() as u64,
                    partitions: parts.clone(),
                },
            );
        }
        let m = Manifest {
            format: FORMAT,
            key: key.to_string(),
            op: op.to_string(),
            node: node.to_string(),
            partition: partition.map(str::to_string),
            ports: entries,
            created_unix: SystemTime::now().duration_since(UNIX_EPOCH).map(|d| d.as_secs()).unwrap_or(0),
            compute_ms,
        };
        let mp = tmp.join("manifest.json");
        let text = serde_json::to_vec_pretty(&m).expect("manifests serialise");
        self.write_file(&mp, &text)?;
        if let Ok(d) = File::open(tmp) {
            let _ = d.sync_all();
        }
        Ok(m)
    }

    fn write_file(&self, p: &Path, bytes: &[u8]) -> Result<(), CacheError> {
        if let Some(h) = &self.write_hook {
            h(p).map_err(io_err(p))?;
        }
        let mut f = File::create(p).map_err(io_err(p))?;
        f.write_all(bytes).map_err(io_err(p))?;
        f.sync_all().map_err(io_err(p))?;
        Ok(())
    }

    /// Takes the advisory lock of a key, blocking until it is free. The lock is
    /// released when the guard drops or the process dies.
    pub fn lock(&self, key: &str) -> Result<File, CacheError> {
        let p = self.root.join("locks").join(format!("{key}.lock"));
        let f = fs::OpenOptions::new().create(true).truncate(false).write(true).open(&p).map_err(io_err(&p))?;
        f.lock().map_err(io_err(&p))?;
        Ok(f)
    }

    /// Every entry's manifest (unreadable entries are skipped; `verify` finds them).
    pub fn list(&self) -> Vec<(String, Option<Manifest>)> {
        let mut out = Vec::new();
        let Ok(shards) = fs::read_dir(self.root.join("entries")) else {
            return out;
        };
        for s in shards.flatten() {
            let Ok(keys) = fs::read_dir(s.path()) else { continue };
            for k in keys.flatten() {
                let key = k.file_name().to_string_lossy().into_owned();
                let m = fs::read(k.path().join("manifest.json")).ok().and_then(|t| serde_json::from_slice(&t).ok());
                out.push((key, m));
            }
        }
        out.sort_by(|a, b| a.0.cmp(&b.0));
        out
    }

    /// Size of an entry on disk.
    pub fn entry_bytes(&self, key: &str) -> u64 {
        fs::read_dir(self.entry_dir(key))
            .map(|d| d.flatten().filter_map(|e| e.metadata().ok()).map(|m| m.len()).sum())
            .unwrap_or(0)
    }

    /// Removes leftovers of interrupted writes older than `min_age_s`.
    pub fn clean_tmp(&self, min_age_s: u64) -> usize {
        let mut n = 0;
        if let Ok(d) = fs::read_dir(self.root.join("tmp")) {
            for e in d.flatten() {
                let old = e
                    .metadata()
                    .and_then(|m| m.modified())
                    .ok()
                    .and_then(|t| t.elapsed().ok())
                    .is_some_and(|a| a.as_secs() >= min_age_s);
                if old && fs::remove_dir_all(e.path()).is_ok() {
                    n += 1;
                }
            }
        }
        n
    }

    /// Removes everything.
    pub fn clear(&self) -> Result<(), CacheError> {
        for sub in ["entries", "tmp", "locks", "verified"] {
            let p = self.root.join(sub);
            if p.exists() {
                fs::remove_dir_all(&p).map_err(io_err(&p))?;
            }
            fs::create_dir_all(&p).map_err(io_err(&p))?;
        }
        Ok(())
    }
}

fn sanitize(s: &str) -> String {
    s.chars().map(|c| if c.is_ascii_alphanumeric() || c == '_' || c == '-' { c } else { '_' }).collect()
}
