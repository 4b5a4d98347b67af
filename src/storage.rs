//! Where logs are read from and outputs go: local paths and `file://`, or object storage
//! (`s3://`, `gs://`, `az://`, `http(s)://` for input) through the `object_store` crate, with
//! credentials from the standard environment.
//!
//! Reads are positioned (`read_at`): a remote log is read with range requests, chunk by
//! chunk, so memory does not depend on its size. Uploads are multipart and complete
//! atomically: a failed upload leaves nothing under the final name. object_store is async; it
//! runs on one small runtime here, and the rest of the program sees blocking calls.

use std::fs::File;
use std::io::{self, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};
use std::sync::{Arc, OnceLock};
use std::time::Duration;

use futures::TryStreamExt;
use object_store::path::Path as ObjPath;
use object_store::{ObjectStore, ObjectStoreExt, RetryConfig};

use crate::error::with_cause;

/// Why a storage operation failed.
#[derive(Debug, thiserror::Error)]
pub enum StorageError {
    /// A URI that is not one of the schemes read or written here.
    #[error("{uri}: {msg}")]
    BadUri { uri: String, msg: String },
    /// The environment has no credentials for the URI's scheme.
    #[error("{uri}: no credentials for {scheme} in the environment (set {hint})")]
    NoCredentials {
        uri: String,
        scheme: &'static str,
        hint: &'static str,
    },
    #[error("{uri}: not found")]
    NotFound { uri: String },
    /// A request that failed after its retries, or a local I/O error.
    #[error("{uri}: {msg}")]
    Failed { uri: String, msg: String },
}

pub type Result<T, E = StorageError> = std::result::Result<T, E>;

/// Retries of remote requests (object_store's backoff; server errors and dropped connections
/// are retried, client errors are not).
#[derive(Clone, Copy, Debug)]
pub struct StoreOptions {
    pub retries: usize,
    pub retry_timeout: Duration,
}

impl Default for StoreOptions {
    fn default() -> Self {
        StoreOptions {
            retries: 5,
            retry_timeout: Duration::from_secs(120),
        }
    }
}

/// Size and version of an object or file: what a plan records and a unit checks.
#[derive(Clone, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Meta {
    pub size: u64,
    /// The ETag of an object; None for a local file.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub etag: Option<String>,
    /// Modification time, ns since the Unix epoch.
    #[serde(skip_serializing_if = "Option::is_none", default)]
    pub mtime_ns: Option<u64>,
}

/// A file or object: a local path, or a key in an object store.
#[derive(Clone)]
pub enum Location {
    Local(PathBuf),
    Remote(Remote),
}

#[derive(Clone)]
pub struct Remote {
    /// The URI as given (normalised), for messages and manifests.
    uri: String,
    store: Arc<dyn ObjectStore>,
    path: ObjPath,
    writable: bool,
}

impl std::fmt::Display for Location {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Location::Local(p) => write!(f, "{}", p.display()),
            Location::Remote(r) => write!(f, "{}", r.uri),
        }
    }
}

impl std::fmt::Debug for Location {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "Location({self})")
    }
}

/// The one runtime object_store's futures run on (its I/O and timers).
fn runtime() -> &'static tokio::runtime::Runtime {
    static RT: OnceLock<tokio::runtime::Runtime> = OnceLock::new();
    RT.get_or_init(|| {
        tokio::runtime::Builder::new_multi_thread()
            .worker_threads(2)
            .thread_name("storage")
            .enable_all()
            .build()
            .expect("a tokio runtime (threads and timers) could not start")
    })
}

fn block_on<F: std::future::Future>(f: F) -> F::Output {
    runtime().block_on(f)
}

/// Whether the variable is set to something.
fn env_set(k: &str) -> bool {
    std::env::var_os(k).is_some_and(|v| !v.is_empty())
}
fn env_true(k: &str) -> bool {
    std::env::var(k).is_ok_and(|v| matches!(v.to_ascii_lowercase().as_str(), "1" | "true"))
}

const S3_HINT: &str = "AWS_ACCESS_KEY_ID and AWS_SECRET_ACCESS_KEY, AWS_WEB_IDENTITY_TOKEN_FILE, \
AWS_CONTAINER_CREDENTIALS_RELATIVE_URI, AWS_SKIP_SIGNATURE=true for a public bucket, or \
AWS_EC2_METADATA_DISABLED=false to ask the instance metadata service";
const GCS_HINT: &str = "GOOGLE_APPLICATION_CREDENTIALS, GOOGLE_SERVICE_ACCOUNT or \
GOOGLE_SERVICE_ACCOUNT_KEY, or GOOGLE_SKIP_SIGNATURE=true";
const AZ_HINT: &str = "AZURE_STORAGE_ACCOUNT_NAME with AZURE_STORAGE_ACCOUNT_KEY, \
AZURE_STORAGE_SAS_KEY, AZURE_STORAGE_TOKEN, AZURE_CLIENT_ID and AZURE_CLIENT_SECRET, \
AZURE_FEDERATED_TOKEN_FILE, or AZURE_STORAGE_USE_EMULATOR=true";

/// Credentials in the environment for S3. Without any, object_store would wait on the
/// instance metadata service, which off a cloud machine means a long hang before a vague
/// error; it is asked only when AWS_EC2_METADATA_DISABLED is set to false.
fn s3_credentials() -> bool {
    env_set("AWS_ACCESS_KEY_ID")
        || env_set("AWS_WEB_IDENTITY_TOKEN_FILE")
        || env_set("AWS_CONTAINER_CREDENTIALS_RELATIVE_URI")
        || env_set("AWS_CONTAINER_CREDENTIALS_FULL_URI")
        || env_true("AWS_SKIP_SIGNATURE")
        || std::env::var("AWS_EC2_METADATA_DISABLED").is_ok_and(|v| v.eq_ignore_ascii_case("false"))
}
fn gcs_credentials() -> bool {
    [
        "GOOGLE_APPLICATION_CREDENTIALS",
        "GOOGLE_SERVICE_ACCOUNT",
        "GOOGLE_SERVICE_ACCOUNT_PATH",
        "GOOGLE_SERVICE_ACCOUNT_KEY",
    ]
    .iter()
    .any(|k| env_set(k))
        || env_true("GOOGLE_SKIP_SIGNATURE")
}
fn azure_credentials() -> bool {
    [
        "AZURE_STORAGE_ACCOUNT_KEY",
        "AZURE_STORAGE_ACCESS_KEY",
        "AZURE_STORAGE_MASTER_KEY",
        "AZURE_STORAGE_SAS_KEY",
        "AZURE_STORAGE_SAS_TOKEN",
        "AZURE_STORAGE_TOKEN",
        "AZURE_CLIENT_SECRET",
        "AZURE_FEDERATED_TOKEN_FILE",
    ]
    .iter()
    .any(|k| env_set(k))
        || env_true("AZURE_STORAGE_USE_EMULATOR")
        || env_true("AZURE_SKIP_SIGNATURE")
}

impl Location {
    /// A path, or a URI of a scheme depthfill reads: `file://`, `s3://`, `gs://`, `az://`
    /// (also `abfs(s)://`, `azure://`), `http(s)://` (read only).
    pub fn parse(s: &str, opts: &StoreOptions) -> Result<Location> {
        let Some((scheme, _)) = s.split_once("://") else {
            return Ok(Location::Local(PathBuf::from(s)));
        };
        let bad = |msg: String| StorageError::BadUri {
            uri: s.to_string(),
            msg,
        };
        let url = url::Url::parse(s).map_err(|e| bad(format!("not a URI ({e})")))?;
        let scheme = scheme.to_ascii_lowercase();
        if scheme == "file" {
            let p = url
                .to_file_path()
                .map_err(|_| bad("not an absolute local path".into()))?;
            return Ok(Location::Local(p));
        }
        let retry = RetryConfig {
            max_retries: opts.retries,
            retry_timeout: opts.retry_timeout,
            ..RetryConfig::default()
        };
        let no_creds = |scheme, hint| StorageError::NoCredentials {
            uri: s.to_string(),
            scheme,
            hint,
        };
        let built =
            |r: object_store::Result<Arc<dyn ObjectStore>>| r.map_err(|e| bad(format!("{e}")));
        let (store, path, writable): (Arc<dyn ObjectStore>, String, bool) = match scheme.as_str() {
            "s3" | "s3a" => {
                if !s3_credentials() {
                    return Err(no_creds("s3", S3_HINT));
                }
                let mut b = object_store::aws::AmazonS3Builder::from_env()
                    .with_url(s)
                    .with_retry(retry);
                // A custom endpoint (MinIO, a test server) on plain HTTP is allowed when the
                // endpoint itself says http://.
                if std::env::var("AWS_ENDPOINT_URL")
                    .or_else(|_| std::env::var("AWS_ENDPOINT"))
                    .is_ok_and(|e| e.starts_with("http://"))
                {
                    b = b.with_allow_http(true);
                }
                let st = built(b.build().map(|s| Arc::new(s) as _))?;
                (st, url.path().to_string(), true)
            }
            "gs" => {
                if !gcs_credentials() {
                    return Err(no_creds("gs", GCS_HINT));
                }
                let b = object_store::gcp::GoogleCloudStorageBuilder::from_env()
                    .with_url(s)
                    .with_retry(retry);
                let st = built(b.build().map(|s| Arc::new(s) as _))?;
                (st, url.path().to_string(), true)
            }
            "az" | "azure" | "abfs" | "abfss" | "adl" => {
                if !azure_credentials() {
                    return Err(no_creds("az", AZ_HINT));
                }
                let b = object_store::azure::MicrosoftAzureBuilder::from_env()
                    .with_url(s)
                    .with_retry(retry);
                let st = built(b.build().map(|s| Arc::new(s) as _))?;
                // az://container/path: the container is the host, the key the path.
                (st, url.path().to_string(), true)
            }
            "http" | "https" => {
                let base = &url[..url::Position::BeforePath];
                let b = object_store::http::HttpBuilder::new()
                    .with_url(base)
                    .with_retry(retry)
                    .with_client_options(
                        object_store::ClientOptions::new().with_allow_http(scheme == "http"),
                    );
                let st = built(b.build().map(|s| Arc::new(s) as _))?;
                (st, url.path().to_string(), false)
            }
            other => {
                return Err(bad(format!(
                    "scheme {other}:// is not supported (file, s3, gs, az, http, https)"
                )))
            }
        };
        let path = ObjPath::from_url_path(&path).map_err(|e| bad(format!("{e}")))?;
        Ok(Location::Remote(Remote {
            uri: s.trim_end_matches('/').to_string(),
            store,
            path,
            writable,
        }))
    }

    /// The same location with a local path made absolute (a manifest runs anywhere).
    pub fn absolute(self) -> Result<Location> {
        match self {
            Location::Local(p) => {
                std::path::absolute(&p)
                    .map(Location::Local)
                    .map_err(|e| StorageError::Failed {
                        uri: p.display().to_string(),
                        msg: e.to_string(),
                    })
            }
            r => Ok(r),
        }
    }

    pub fn is_remote(&self) -> bool {
        matches!(self, Location::Remote(_))
    }

    /// The local path, for a local location.
    pub fn local(&self) -> Option<&Path> {
        match self {
            Location::Local(p) => Some(p),
            Location::Remote(_) => None,
        }
    }

    /// `self/name` (a URI gets `/name`, a path a component).
    pub fn join(&self, name: &str) -> Location {
        match self {
            Location::Local(p) => Location::Local(p.join(name)),
            Location::Remote(r) => {
                let mut path = r.path.clone();
                for part in name.split('/').filter(|p| !p.is_empty()) {
                    path = path.clone().join(part);
                }
                Location::Remote(Remote {
                    uri: format!("{}/{}", r.uri, name.trim_matches('/')),
                    store: r.store.clone(),
                    path,
                    writable: r.writable,
                })
            }
        }
    }

    /// The last component of the name.
    pub fn file_name(&self) -> String {
        match self {
            Location::Local(p) => p
                .file_name()
                .map(|s| s.to_string_lossy().into_owned())
                .unwrap_or_default(),
            Location::Remote(r) => r.path.filename().unwrap_or_default().to_string(),
        }
    }

    fn failed(&self, e: impl std::fmt::Display) -> StorageError {
        StorageError::Failed {
            uri: self.to_string(),
            msg: e.to_string(),
        }
    }

    fn store_error(&self, e: object_store::Error) -> StorageError {
        match e {
            object_store::Error::NotFound { .. } => StorageError::NotFound {
                uri: self.to_string(),
            },
            e => self.failed(with_cause(&e)),
        }
    }

    /// Size and version; None when there is nothing under the name.
    pub fn head(&self) -> Result<Option<Meta>> {
        match self {
            Location::Local(p) => match std::fs::metadata(p) {
                Ok(m) if m.is_file() => Ok(Some(Meta {
                    size: m.len(),
                    etag: None,
                    mtime_ns: m
                        .modified()
                        .ok()
                        .and_then(|t| t.duration_since(std::time::UNIX_EPOCH).ok())
                        .map(|d| d.as_nanos() as u64),
                })),
                Ok(_) => Err(self.failed("not a regular file")),
                Err(e) if e.kind() == io::ErrorKind::NotFound => Ok(None),
                Err(e) => Err(self.failed(e)),
            },
            Location::Remote(r) => match block_on(r.store.head(&r.path)) {
                Ok(m) => Ok(Some(Meta {
                    size: m.size,
                    etag: m.e_tag.as_deref().map(bare_etag),
                    mtime_ns: None,
                })),
                Err(object_store::Error::NotFound { .. }) => Ok(None),
                Err(e) => Err(self.store_error(e)),
            },
        }
    }

    /// Opens for positioned reads.
    pub fn open(&self) -> Result<Arc<dyn ByteSource>> {
        match self {
            Location::Local(p) => {
                let f = File::open(p).map_err(|e| match e.kind() {
                    io::ErrorKind::NotFound => StorageError::NotFound {
                        uri: self.to_string(),
                    },
                    _ => self.failed(e),
                })?;
                let len = f.metadata().map_err(|e| self.failed(e))?.len();
                Ok(Arc::new(LocalSource { file: f, len }))
            }
            Location::Remote(r) => {
                let meta = self
                    .head()?
                    .ok_or_else(|| StorageError::NotFound { uri: r.uri.clone() })?;
                self.open_sized(meta.size)
            }
        }
    }

    /// As [`Self::open`] for an object whose size is already known (from a listing or a
    /// HEAD): no request of its own.
    pub fn open_sized(&self, size: u64) -> Result<Arc<dyn ByteSource>> {
        match self {
            Location::Local(_) => self.open(),
            Location::Remote(r) => Ok(Arc::new(RemoteSource {
                remote: r.clone(),
                len: size,
            })),
        }
    }

    /// The whole content of a small file (a manifest, a summary).
    pub fn read_all(&self) -> Result<Vec<u8>> {
        match self {
            Location::Local(p) => std::fs::read(p).map_err(|e| match e.kind() {
                io::ErrorKind::NotFound => StorageError::NotFound {
                    uri: self.to_string(),
                },
                _ => self.failed(e),
            }),
            Location::Remote(r) => block_on(async {
                let got = r.store.get(&r.path).await?;
                got.bytes().await
            })
            .map(|b| b.to_vec())
            .map_err(|e| self.store_error(e)),
        }
    }

    fn check_writable(&self) -> Result<()> {
        match self {
            Location::Remote(r) if !r.writable => Err(StorageError::BadUri {
                uri: r.uri.clone(),
                msg: "http(s):// is for input only".into(),
            }),
            _ => Ok(()),
        }
    }

    /// Writes a small file whole: a temporary name and a rename locally, one PUT remotely
    /// (an object appears whole or not at all).
    pub fn write_all(&self, data: &[u8]) -> Result<()> {
        self.check_writable()?;
        match self {
            Location::Local(p) => {
                let dir = p.parent().filter(|d| !d.as_os_str().is_empty());
                let dir = dir.unwrap_or(Path::new("."));
                std::fs::create_dir_all(dir).map_err(|e| self.failed(e))?;
                let mut tmp = tempfile::Builder::new()
                    .prefix(&format!(".{}.", self.file_name()))
                    .suffix(".tmp")
                    .tempfile_in(dir)
                    .map_err(|e| self.failed(e))?;
                io::Write::write_all(&mut tmp, data).map_err(|e| self.failed(e))?;
                tmp.as_file().sync_all().map_err(|e| self.failed(e))?;
                // Readable as any other output (a temporary file is private).
                let perms = std::os::unix::fs::PermissionsExt::from_mode(0o644);
                tmp.as_file()
                    .set_permissions(perms)
                    .map_err(|e| self.failed(e))?;
                tmp.persist(p).map_err(|e| self.failed(e.error))?;
                Ok(())
            }
            Location::Remote(r) => block_on(r.store.put(&r.path, data.to_vec().into()))
                .map(|_| ())
                .map_err(|e| self.store_error(e)),
        }
    }

    /// Puts a finished local file under this name: a rename when both are local (same
    /// filesystem; else a copy to a temporary name first), a multipart upload remotely, which
    /// is aborted on failure so that nothing appears under the name.
    pub fn put_file(&self, local: &Path) -> Result<()> {
        self.check_writable()?;
        match self {
            Location::Local(p) => {
                if let Some(d) = p.parent().filter(|d| !d.as_os_str().is_empty()) {
                    std::fs::create_dir_all(d).map_err(|e| self.failed(e))?;
                }
                if std::fs::rename(local, p).is_ok() {
                    return Ok(());
                }
                let dir = p.parent().filter(|d| !d.as_os_str().is_empty());
                let tmp = tempfile::Builder::new()
                    .prefix(&format!(".{}.", self.file_name()))
                    .suffix(".tmp")
                    .tempfile_in(dir.unwrap_or(Path::new(".")))
                    .map_err(|e| self.failed(e))?;
                std::fs::copy(local, tmp.path()).map_err(|e| self.failed(e))?;
                tmp.persist(p).map_err(|e| self.failed(e.error))?;
                Ok(())
            }
            Location::Remote(r) => {
                let mut file = File::open(local).map_err(|e| self.failed(e))?;
                block_on(upload(r, &mut file)).map_err(|e| match e {
                    UploadError::Read(e) => {
                        self.failed(format!("reading {}: {e}", local.display()))
                    }
                    UploadError::Store(e) => {
                        self.failed(format!("upload failed, aborted: {}", with_cause(&e)))
                    }
                })
            }
        }
    }

    /// Removes the file or object, if there is one.
    pub fn delete(&self) -> Result<()> {
        self.check_writable()?;
        match self {
            Location::Local(p) => match std::fs::remove_file(p) {
                Err(e) if e.kind() != io::ErrorKind::NotFound => Err(self.failed(e)),
                _ => Ok(()),
            },
            Location::Remote(r) => match block_on(r.store.delete(&r.path)) {
                Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
                Err(e) => Err(self.store_error(e)),
            },
        }
    }

    /// The `.mcap` files under this folder or prefix, sorted by name, with their metadata.
    pub fn list_logs(&self) -> Result<Vec<(Location, Meta)>> {
        match self {
            Location::Local(dir) => {
                let mut out = Vec::new();
                let mut stack = vec![dir.clone()];
                while let Some(d) = stack.pop() {
                    let rd = std::fs::read_dir(&d).map_err(|e| self.failed(e))?;
                    for e in rd {
                        let p = e.map_err(|e| self.failed(e))?.path();
                        if p.is_dir() {
                            stack.push(p);
                        } else if p.extension().is_some_and(|x| x == "mcap") {
                            let loc = Location::Local(p);
                            if let Some(m) = loc.head()? {
                                out.push((loc, m));
                            }
                        }
                    }
                }
                out.sort_by_key(|(l, _)| l.to_string());
                Ok(out)
            }
            Location::Remote(r) => {
                let metas: Vec<object_store::ObjectMeta> =
                    block_on(r.store.list(Some(&r.path)).try_collect())
                        .map_err(|e| self.store_error(e))?;
                let base = r.uri.trim_end_matches('/');
                let prefix = r.path.as_ref();
                let mut out: Vec<(Location, Meta)> = metas
                    .into_iter()
                    .filter(|m| m.location.as_ref().ends_with(".mcap"))
                    .map(|m| {
                        let rel = m
                            .location
                            .as_ref()
                            .strip_prefix(prefix)
                            .unwrap_or(m.location.as_ref())
                            .trim_start_matches('/')
                            .to_string();
                        let loc = Location::Remote(Remote {
                            uri: format!("{base}/{rel}"),
                            store: r.store.clone(),
                            path: m.location.clone(),
                            writable: r.writable,
                        });
                        let meta = Meta {
                            size: m.size,
                            etag: m.e_tag.as_deref().map(bare_etag),
                            mtime_ns: None,
                        };
                        (loc, meta)
                    })
                    .collect();
                out.sort_by_key(|(l, _)| l.to_string());
                Ok(out)
            }
        }
    }

    /// Whether this names a folder or prefix rather than one log: a local folder, or a URI
    /// ending in `/`.
    pub fn is_prefix(uri: &str) -> bool {
        if uri.contains("://") && !uri.starts_with("file://") {
            uri.ends_with('/')
        } else {
            let p = uri.strip_prefix("file://").unwrap_or(uri);
            Path::new(p).is_dir()
        }
    }
}

/// An ETag without its quotes: stores quote it in one answer and not in another (Azure's
/// listings and HEAD).
fn bare_etag(e: &str) -> String {
    e.trim_start_matches("W/").trim_matches('"').to_string()
}

enum UploadError {
    Read(io::Error),
    Store(object_store::Error),
}

/// Parts of this size go up at once (S3's minimum is 5 MiB); at most this many in flight.
const PART: usize = 8 << 20;
const PARTS_IN_FLIGHT: usize = 2;

async fn upload(r: &Remote, file: &mut File) -> std::result::Result<(), UploadError> {
    let up = r
        .store
        .put_multipart(&r.path)
        .await
        .map_err(UploadError::Store)?;
    let mut w = object_store::WriteMultipart::new_with_chunk_size(up, PART);
    let mut buf = vec![0u8; PART];
    loop {
        let n = match read_full(file, &mut buf) {
            Ok(n) => n,
            Err(e) => {
                let _ = w.abort().await;
                return Err(UploadError::Read(e));
            }
        };
        if n == 0 {
            break;
        }
        if let Err(e) = w.wait_for_capacity(PARTS_IN_FLIGHT).await {
            let _ = w.abort().await;
            return Err(UploadError::Store(e));
        }
        w.write(&buf[..n]);
    }
    // `finish` aborts the upload itself when a part or the completion fails.
    w.finish().await.map(|_| ()).map_err(UploadError::Store)
}

fn read_full(f: &mut File, buf: &mut [u8]) -> io::Result<usize> {
    let mut n = 0;
    while n < buf.len() {
        match f.read(&mut buf[n..])? {
            0 => break,
            k => n += k,
        }
    }
    Ok(n)
}

/// An I/O error of the storage itself (a request that failed after its retries, a disk
/// error), as opposed to a file that is short or damaged: it travels inside `io::Error` so
/// that readers can tell the two apart. A run stops on it rather than skipping data.
#[derive(Debug)]
pub struct SourceFailure(pub String);

impl std::fmt::Display for SourceFailure {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}
impl std::error::Error for SourceFailure {}

/// The storage failure inside an I/O error, if it is one.
pub fn source_failure(e: &io::Error) -> Option<&SourceFailure> {
    e.get_ref().and_then(|e| e.downcast_ref::<SourceFailure>())
}

/// Positioned reads of one file or object.
pub trait ByteSource: Send + Sync {
    fn len(&self) -> u64;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// Fills `buf` from `offset`; an error where the source holds fewer bytes.
    fn read_at(&self, offset: u64, buf: &mut [u8]) -> io::Result<()>;
}

struct LocalSource {
    file: File,
    len: u64,
}

impl ByteSource for LocalSource {
    fn len(&self) -> u64 {
        self.len
    }
    fn read_at(&self, offset: u64, buf: &mut [u8]) -> io::Result<()> {
        std::os::unix::fs::FileExt::read_exact_at(&self.file, buf, offset).map_err(|e| {
            if e.kind() == io::ErrorKind::UnexpectedEof {
                e
            } else {
                io::Error::other(SourceFailure(e.to_string()))
            }
        })
    }
}

struct RemoteSource {
    remote: Remote,
    len: u64,
}

impl ByteSource for RemoteSource {
    fn len(&self) -> u64 {
        self.len
    }
    fn read_at(&self, offset: u64, buf: &mut [u8]) -> io::Result<()> {
        if buf.is_empty() {
            return Ok(());
        }
        let end = offset + buf.len() as u64;
        if end > self.len {
            return Err(io::Error::new(
                io::ErrorKind::UnexpectedEof,
                format!(
                    "{}: {end} bytes wanted, the object has {}",
                    self.remote.uri, self.len
                ),
            ));
        }
        let got = block_on(self.remote.store.get_range(&self.remote.path, offset..end))
            .map_err(|e| io::Error::other(SourceFailure(with_cause(&e))))?;
        if got.len() != buf.len() {
            return Err(io::Error::new(
                io::ErrorKind::UnexpectedEof,
                format!(
                    "{}: range {offset}..{end} returned {} bytes",
                    self.remote.uri,
                    got.len()
                ),
            ));
        }
        buf.copy_from_slice(&got);
        Ok(())
    }
}

/// A `Read + Seek` view of a source, reading ahead in blocks (one range request each for
/// an object).
pub struct Cursor {
    src: Arc<dyn ByteSource>,
    pos: u64,
    block: Vec<u8>,
    block_at: u64,
    block_size: usize,
}

impl Cursor {
    pub fn new(src: Arc<dyn ByteSource>, block_size: usize) -> Self {
        Cursor {
            src,
            pos: 0,
            block: Vec::new(),
            block_at: 0,
            block_size,
        }
    }
}

impl Read for Cursor {
    fn read(&mut self, out: &mut [u8]) -> io::Result<usize> {
        let len = self.src.len();
        if self.pos >= len || out.is_empty() {
            return Ok(0);
        }
        let in_block =
            self.pos >= self.block_at && self.pos < self.block_at + self.block.len() as u64;
        if !in_block {
            // Near the end the block reaches back instead, so the footer and the summary
            // before it (what a plan reads) come in one request.
            let at = self.pos.min(len.saturating_sub(self.block_size as u64));
            let n = (self.block_size as u64).min(len - at) as usize;
            self.block.resize(n, 0);
            self.src.read_at(at, &mut self.block)?;
            self.block_at = at;
        }
        let from = (self.pos - self.block_at) as usize;
        let n = out.len().min(self.block.len() - from);
        out[..n].copy_from_slice(&self.block[from..from + n]);
        self.pos += n as u64;
        Ok(n)
    }
}

impl Seek for Cursor {
    fn seek(&mut self, to: SeekFrom) -> io::Result<u64> {
        let len = self.src.len() as i128;
        let p = match to {
            SeekFrom::Start(p) => p as i128,
            SeekFrom::End(d) => len + d as i128,
            SeekFrom::Current(d) => self.pos as i128 + d as i128,
        };
        if p < 0 {
            return Err(io::Error::new(
                io::ErrorKind::InvalidInput,
                "seek before the start",
            ));
        }
        self.pos = p as u64;
        Ok(self.pos)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn paths_and_file_uris_are_local_and_unknown_schemes_are_refused() {
        let o = StoreOptions::default();
        assert!(
            matches!(Location::parse("logs/a.mcap", &o), Ok(Location::Local(p)) if p == Path::new("logs/a.mcap"))
        );
        assert!(
            matches!(Location::parse("file:///data/a.mcap", &o), Ok(Location::Local(p)) if p == Path::new("/data/a.mcap"))
        );
        let e = Location::parse("ftp://host/a.mcap", &o).unwrap_err();
        assert!(e.to_string().contains("ftp:// is not supported"), "{e}");
    }

    #[test]
    fn a_cursor_reads_across_blocks_and_seeks() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("x.bin");
        let data: Vec<u8> = (0..10_000u32).map(|i| (i % 251) as u8).collect();
        std::fs::write(&p, &data).unwrap();
        let src = Location::Local(p).open().unwrap();
        let mut c = Cursor::new(src, 333);
        let mut all = Vec::new();
        c.read_to_end(&mut all).unwrap();
        assert_eq!(all, data);
        c.seek(SeekFrom::End(-10)).unwrap();
        let mut tail = [0u8; 10];
        c.read_exact(&mut tail).unwrap();
        assert_eq!(&tail[..], &data[data.len() - 10..]);
    }

    #[test]
    fn a_local_put_file_replaces_the_target_whole() {
        let dir = tempfile::tempdir().unwrap();
        let src = dir.path().join("staged.bin");
        std::fs::write(&src, b"new").unwrap();
        let dst = Location::Local(dir.path().join("out/final.bin"));
        dst.put_file(&src).unwrap();
        assert_eq!(
            std::fs::read(dir.path().join("out/final.bin")).unwrap(),
            b"new"
        );
        assert_eq!(dst.head().unwrap().unwrap().size, 3);
        dst.delete().unwrap();
        assert!(dst.head().unwrap().is_none());
    }
}
