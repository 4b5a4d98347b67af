//! Output files that never touch the input or each other.
//!
//! Every path is resolved before anything is opened (symlinks, then device and inode), and a
//! run refuses an output that is its input or another output. Each output file is written
//! under a temporary name in its own directory and renamed over its final name only when the
//! run ends well (or is interrupted and finalised); a failed run leaves earlier files as they
//! were and keeps what it wrote as `NAME.partial`. A folder of per-frame files is staged the
//! same way and guarded by a lock file against a second run.

use std::fs::File;
use std::io::Write;
use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};

use crate::error::{Error, Result};

/// Where a path really points: its canonical form and, for an existing file, its device and
/// inode (which also catch hard links).
#[derive(Clone, Debug, PartialEq, Eq)]
struct Identity {
    canonical: PathBuf,
    inode: Option<(u64, u64)>,
}

impl Identity {
    fn same(&self, other: &Identity) -> bool {
        self.canonical == other.canonical
            || matches!((self.inode, other.inode), (Some(a), Some(b)) if a == b)
    }
}

fn identity(p: &Path) -> Result<Identity> {
    match std::fs::metadata(p) {
        Ok(m) => Ok(Identity {
            canonical: std::fs::canonicalize(p).map_err(|e| Error::io(p, e))?,
            inode: Some((m.dev(), m.ino())),
        }),
        Err(e) if e.kind() == std::io::ErrorKind::NotFound => {
            let name = p
                .file_name()
                .ok_or_else(|| Error::format(p, "an output path must name a file"))?;
            let parent = match p.parent() {
                Some(d) if !d.as_os_str().is_empty() => d,
                _ => Path::new("."),
            };
            let dir = std::fs::canonicalize(parent).map_err(|e| Error::io(p, e))?;
            Ok(Identity {
                canonical: dir.join(name),
                inode: None,
            })
        }
        Err(e) => Err(Error::io(p, e)),
    }
}

/// Checks that an input exists, is a regular file (not a FIFO, device or folder, which could
/// block or never end) and is not empty. `stat` does not open the file, so it cannot block.
pub fn check_input(p: &Path) -> Result<()> {
    let m = std::fs::metadata(p).map_err(|e| Error::io(p, e))?;
    if !m.is_file() {
        let kind = if m.is_dir() {
            "a folder"
        } else {
            use std::os::unix::fs::FileTypeExt;
            let t = m.file_type();
            if t.is_fifo() {
                "a FIFO"
            } else if t.is_char_device() || t.is_block_device() {
                "a device"
            } else if t.is_socket() {
                "a socket"
            } else {
                "a special file"
            }
        };
        return Err(Error::NotRegularFile {
            path: p.to_path_buf(),
            kind,
        });
    }
    if m.len() == 0 {
        return Err(Error::EmptyFile(p.to_path_buf()));
    }
    Ok(())
}

/// One path a run reads or writes, named by its role for messages ("input", "--out", ...).
pub struct Role<'a> {
    pub role: &'a str,
    pub path: &'a Path,
}

/// The checks before a command opens anything: each input (role, path) is a regular, non-empty
/// file ([`check_input`]), and no output that is given resolves to an input or to another
/// output ([`check_distinct`]).
pub fn check_paths(inputs: &[(&str, &Path)], outputs: &[(&str, Option<&Path>)]) -> Result<()> {
    for (_, p) in inputs {
        check_input(p)?;
    }
    let roles: Vec<Role<'_>> = inputs
        .iter()
        .map(|&(role, path)| Role { role, path })
        .chain(
            outputs
                .iter()
                .filter_map(|&(role, p)| p.map(|path| Role { role, path })),
        )
        .collect();
    check_distinct(&roles)
}

/// Refuses any output that resolves to the input or to another output, naming both.
pub fn check_distinct(paths: &[Role<'_>]) -> Result<()> {
    let ids = paths
        .iter()
        .map(|r| identity(r.path))
        .collect::<Result<Vec<_>>>()?;
    for i in 0..paths.len() {
        for j in i + 1..paths.len() {
            if ids[i].same(&ids[j]) {
                return Err(Error::PathConflict {
                    first: paths[i].role.to_string(),
                    second: paths[j].role.to_string(),
                    path: paths[j].path.to_path_buf(),
                    resolved: ids[j].canonical.clone(),
                });
            }
        }
    }
    Ok(())
}

/// `NAME.partial` beside `path`.
pub fn partial_name(path: &Path) -> PathBuf {
    let mut s = path.as_os_str().to_owned();
    s.push(".partial");
    PathBuf::from(s)
}

/// Flushes a finished file to the disk before it is renamed into place.
fn sync_file(p: &Path) -> std::io::Result<()> {
    File::open(p)?.sync_all()
}

fn sync_dir(dir: &Path) {
    // Makes the rename durable; a folder that cannot be opened for syncing (some network
    // file systems) still has the rename, just not its durability guarantee.
    if let Ok(d) = File::open(dir) {
        let _ = d.sync_all();
    }
}

fn parent_of(p: &Path) -> &Path {
    match p.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    }
}

/// The process's file-creation mask, so staged files get the mode a plain create would give
/// them (temporary files are otherwise private to their owner).
fn umask() -> u32 {
    static MASK: std::sync::OnceLock<u32> = std::sync::OnceLock::new();
    *MASK.get_or_init(|| {
        // SAFETY: umask only swaps the process's mask; it is read once and put back at once.
        let m = unsafe { libc::umask(0o022) };
        unsafe { libc::umask(m) };
        m as u32
    })
}

/// An output file written under a temporary name beside its final one.
pub struct StagedFile {
    target: PathBuf,
    temp: Option<tempfile::TempPath>,
    no_clobber: bool,
}

impl StagedFile {
    /// Creates the temporary file now, so an unwritable folder fails before any work;
    /// with `no_clobber` an existing target is refused.
    pub fn new(target: &Path, no_clobber: bool) -> Result<Self> {
        if no_clobber && std::fs::symlink_metadata(target).is_ok() {
            return Err(Error::OutputExists(target.to_path_buf()));
        }
        let name = target
            .file_name()
            .ok_or_else(|| Error::format(target, "an output path must name a file"))?;
        let dir = parent_of(target);
        // The extension stays last: writers that choose the format by it see the real one.
        let suffix = match target.extension() {
            Some(e) => format!(".tmp.{}", e.to_string_lossy()),
            None => ".tmp".to_string(),
        };
        let temp = tempfile::Builder::new()
            .prefix(&format!(".{}.", name.to_string_lossy()))
            .suffix(&suffix)
            .permissions(std::fs::Permissions::from_mode(0o666 & !umask()))
            .tempfile_in(dir)
            .map_err(|e| Error::io(target, e))?
            .into_temp_path();
        Ok(StagedFile {
            target: target.to_path_buf(),
            temp: Some(temp),
            no_clobber,
        })
    }

    /// The path to write to.
    pub fn path(&self) -> &Path {
        self.temp.as_deref().expect("not yet committed")
    }

    pub fn target(&self) -> &Path {
        &self.target
    }

    fn take(&mut self) -> Result<tempfile::TempPath> {
        let temp = self.temp.take().expect("committed once");
        sync_file(&temp).map_err(|e| Error::io(&self.target, e))?;
        Ok(temp)
    }

    /// Renames the finished file over its target (refusing an existing one with no-clobber).
    pub fn commit(mut self) -> Result<PathBuf> {
        let temp = self.take()?;
        let r = if self.no_clobber {
            temp.persist_noclobber(&self.target)
        } else {
            temp.persist(&self.target)
        };
        r.map_err(|e| {
            if e.error.kind() == std::io::ErrorKind::AlreadyExists {
                Error::OutputExists(self.target.clone())
            } else {
                Error::io(&self.target, e.error)
            }
        })?;
        sync_dir(parent_of(&self.target));
        Ok(self.target.clone())
    }

    /// Keeps what was written as `NAME.partial`, leaving the target as it was.
    pub fn keep_partial(mut self) -> Result<PathBuf> {
        let partial = partial_name(&self.target);
        let temp = self.take()?;
        temp.persist(&partial)
            .map_err(|e| Error::io(&partial, e.error))?;
        sync_dir(parent_of(&partial));
        Ok(partial)
    }

    /// Removes the temporary file (an output that could not be closed validly).
    pub fn discard(mut self) {
        self.temp.take();
    }
}

/// Name of the lock file that marks a folder in use by a run.
pub const LOCK_NAME: &str = ".depthfill.lock";

/// Holds a folder for one run: a lock file made with `O_EXCL`, holding the owner's pid.
/// A lock whose process is gone is taken over with a warning.
pub struct DirLock {
    path: PathBuf,
}

impl DirLock {
    pub fn acquire(dir: &Path) -> Result<Self> {
        let path = dir.join(LOCK_NAME);
        for _ in 0..2 {
            match std::fs::OpenOptions::new()
                .write(true)
                .create_new(true)
                .open(&path)
            {
                Ok(mut f) => {
                    write!(f, "{}", std::process::id()).map_err(|e| Error::io(&path, e))?;
                    return Ok(DirLock { path });
                }
                Err(e) if e.kind() == std::io::ErrorKind::AlreadyExists => {
                    let owner = std::fs::read_to_string(&path)
                        .ok()
                        .and_then(|s| s.trim().parse::<u32>().ok());
                    match owner {
                        Some(pid) if process_alive(pid) => {
                            return Err(Error::FolderInUse {
                                dir: dir.to_path_buf(),
                                pid,
                                lock: path,
                            })
                        }
                        // An unreadable lock may be one being written this instant.
                        None if lock_is_fresh(&path) => {
                            return Err(Error::FolderInUse {
                                dir: dir.to_path_buf(),
                                pid: 0,
                                lock: path,
                            })
                        }
                        _ => {
                            tracing::warn!(
                                "{}: taking over a stale lock (its run is gone)",
                                path.display()
                            );
                            let _ = std::fs::remove_file(&path);
                        }
                    }
                }
                Err(e) => return Err(Error::io(&path, e)),
            }
        }
        Err(Error::FolderInUse {
            dir: dir.to_path_buf(),
            pid: 0,
            lock: path,
        })
    }
}

impl Drop for DirLock {
    fn drop(&mut self) {
        let _ = std::fs::remove_file(&self.path);
    }
}

fn process_alive(pid: u32) -> bool {
    Path::new(&format!("/proc/{pid}")).exists()
}

fn lock_is_fresh(p: &Path) -> bool {
    std::fs::metadata(p)
        .and_then(|m| m.modified())
        .ok()
        .and_then(|t| t.elapsed().ok())
        .is_some_and(|age| age.as_secs() < 5)
}

/// A folder of per-frame files, staged in a hidden sub-folder and moved into place when the
/// run ends well; a failed run's files go to `DIR/run.partial/` instead.
pub struct StagedDir {
    dir: PathBuf,
    staging: PathBuf,
    no_clobber: bool,
    _lock: DirLock,
}

impl Drop for StagedDir {
    fn drop(&mut self) {
        // Gone already after a commit or keep_partial; this clears an abandoned one.
        let _ = std::fs::remove_dir_all(&self.staging);
    }
}

impl StagedDir {
    pub fn new(dir: &Path, no_clobber: bool) -> Result<Self> {
        std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
        let lock = DirLock::acquire(dir)?;
        let staging = dir.join(format!(".depthfill-{}.tmp", std::process::id()));
        if staging.exists() {
            std::fs::remove_dir_all(&staging).map_err(|e| Error::io(&staging, e))?;
        }
        std::fs::create_dir(&staging).map_err(|e| Error::io(&staging, e))?;
        Ok(StagedDir {
            dir: dir.to_path_buf(),
            staging,
            no_clobber,
            _lock: lock,
        })
    }

    /// Where a file named `name` is written during the run.
    pub fn path(&self, name: &str) -> PathBuf {
        self.staging.join(name)
    }

    /// The hidden folder files are written to during the run.
    pub fn staging(&self) -> &Path {
        &self.staging
    }

    fn entries(&self) -> Result<Vec<PathBuf>> {
        let mut v = std::fs::read_dir(&self.staging)
            .map_err(|e| Error::io(&self.staging, e))?
            .map(|e| e.map(|e| e.path()).map_err(|e| Error::io(&self.staging, e)))
            .collect::<Result<Vec<_>>>()?;
        v.sort();
        Ok(v)
    }

    /// Moves every staged file into the folder, replacing files of the same name (with
    /// no-clobber, an existing name fails the commit before anything moves).
    pub fn commit(self) -> Result<usize> {
        let files = self.entries()?;
        for f in &files {
            sync_file(f).map_err(|e| Error::io(f, e))?;
        }
        if self.no_clobber {
            if let Some(f) = files
                .iter()
                .map(|f| self.dir.join(f.file_name().expect("file")))
                .find(|t| t.exists())
            {
                return Err(Error::OutputExists(f));
            }
        }
        for f in &files {
            let to = self.dir.join(f.file_name().expect("file"));
            std::fs::rename(f, &to).map_err(|e| Error::io(&to, e))?;
        }
        let _ = std::fs::remove_dir(&self.staging);
        sync_dir(&self.dir);
        Ok(files.len())
    }

    /// Keeps this run's files in `DIR/run.partial/` (replacing an older one).
    pub fn keep_partial(self) -> Result<PathBuf> {
        let partial = self.dir.join("run.partial");
        if partial.exists() {
            std::fs::remove_dir_all(&partial).map_err(|e| Error::io(&partial, e))?;
        }
        std::fs::rename(&self.staging, &partial).map_err(|e| Error::io(&partial, e))?;
        Ok(partial)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_symlink_or_hard_link_to_the_input_is_the_input() {
        let dir = tempfile::tempdir().unwrap();
        let input = dir.path().join("in.mcap");
        std::fs::write(&input, b"x").unwrap();
        let link = dir.path().join("link.mcap");
        std::os::unix::fs::symlink(&input, &link).unwrap();
        let hard = dir.path().join("hard.mcap");
        std::fs::hard_link(&input, &hard).unwrap();
        let other = dir.path().join("out.mcap");
        for p in [&input, &link, &hard] {
            let e = check_distinct(&[
                Role {
                    role: "input",
                    path: &input,
                },
                Role {
                    role: "--out",
                    path: p,
                },
            ])
            .unwrap_err()
            .to_string();
            assert!(e.contains("input") && e.contains("--out"), "{e}");
        }
        let rel = dir.path().join("sub/../out.mcap");
        std::fs::create_dir(dir.path().join("sub")).unwrap();
        assert!(check_distinct(&[
            Role {
                role: "--out",
                path: &other
            },
            Role {
                role: "--rrd",
                path: &rel
            }
        ])
        .is_err());
        assert!(check_distinct(&[
            Role {
                role: "input",
                path: &input
            },
            Role {
                role: "--out",
                path: &other
            }
        ])
        .is_ok());
    }

    #[test]
    fn a_staged_file_replaces_its_target_only_on_commit() {
        let dir = tempfile::tempdir().unwrap();
        let target = dir.path().join("out.bin");
        std::fs::write(&target, b"old").unwrap();
        let s = StagedFile::new(&target, false).unwrap();
        std::fs::write(s.path(), b"new").unwrap();
        assert_eq!(std::fs::read(&target).unwrap(), b"old");
        s.commit().unwrap();
        assert_eq!(std::fs::read(&target).unwrap(), b"new");

        let s = StagedFile::new(&target, false).unwrap();
        std::fs::write(s.path(), b"half").unwrap();
        let partial = s.keep_partial().unwrap();
        assert_eq!(std::fs::read(&target).unwrap(), b"new");
        assert_eq!(std::fs::read(&partial).unwrap(), b"half");
        assert_eq!(partial, dir.path().join("out.bin.partial"));

        assert!(matches!(
            StagedFile::new(&target, true),
            Err(Error::OutputExists(_))
        ));
        // Nothing temporary is left behind.
        let left: Vec<_> = std::fs::read_dir(dir.path())
            .unwrap()
            .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
            .filter(|n| n.contains(".tmp"))
            .collect();
        assert!(left.is_empty(), "{left:?}");
    }

    #[test]
    fn a_folder_in_use_is_refused_and_a_stale_lock_is_taken_over() {
        let dir = tempfile::tempdir().unwrap();
        let held = StagedDir::new(dir.path(), false).unwrap();
        let e = StagedDir::new(dir.path(), false).err().unwrap();
        assert!(matches!(e, Error::FolderInUse { .. }), "{e}");
        drop(held);
        // A lock left by a process that no longer exists.
        std::fs::write(dir.path().join(LOCK_NAME), "999999999").unwrap();
        let d = StagedDir::new(dir.path(), false).unwrap();
        std::fs::write(d.path("a.ply"), b"1").unwrap();
        assert_eq!(d.commit().unwrap(), 1);
        assert_eq!(std::fs::read(dir.path().join("a.ply")).unwrap(), b"1");
        assert!(!dir.path().join(LOCK_NAME).exists());
    }

    #[test]
    fn inputs_that_are_not_regular_files_or_are_empty_are_refused() {
        let dir = tempfile::tempdir().unwrap();
        assert!(matches!(
            check_input(dir.path()),
            Err(Error::NotRegularFile {
                kind: "a folder",
                ..
            })
        ));
        assert!(matches!(
            check_input(Path::new("/dev/null")),
            Err(Error::NotRegularFile {
                kind: "a device",
                ..
            })
        ));
        let empty = dir.path().join("empty.mcap");
        std::fs::write(&empty, b"").unwrap();
        assert!(matches!(check_input(&empty), Err(Error::EmptyFile(_))));
    }
}
