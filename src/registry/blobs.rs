//! Where the registry keeps bytes: checkpoint weights and registered recordings, through the
//! `object_store` crate: a local directory (the data directory) by default, an S3-compatible
//! bucket by URL (`s3://bucket/prefix`, credentials and endpoint from the `AWS_*` environment).
//!
//! Checkpoint objects are immutable and content-addressed (their key holds the SHA-256 the
//! registry records); [`BlobStore::verified_file`] checks that hash on every load and refuses a
//! corrupted object with an error naming the key and both hashes. A replica keeps the objects of
//! a remote store it has loaded in a local cache (`cache/` under its data directory).

use std::path::{Path, PathBuf};
use std::sync::Arc;

use object_store::aws::AmazonS3Builder;
use object_store::local::LocalFileSystem;
use object_store::path::Path as ObjectPath;
use object_store::{ObjectStore, ObjectStoreExt, PutPayload};
use sha2::{Digest, Sha256};

use super::{RegistryError, write_atomically_with, write_file_atomically};

/// Lower-case hex SHA-256 of `bytes`.
pub fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

/// An object store and, for a remote one, this replica's cache of it.
#[derive(Debug, Clone)]
pub struct BlobStore {
    store: Arc<dyn ObjectStore>,
    /// The URL it was opened from (for messages).
    url: String,
    /// The directory objects live in when the store is local (key = relative path).
    local_root: Option<PathBuf>,
    /// Where a remote store's objects are cached.
    cache_dir: PathBuf,
}

fn store_err(key: &str, e: impl std::fmt::Display) -> RegistryError {
    RegistryError::Io { path: key.to_string(), message: format!("object store: {e}") }
}

impl BlobStore {
    /// Opens the store at `url`, or the local directory `data_dir` when `url` is `None`.
    /// `file:///abs/dir` names another local directory; `s3://bucket[/prefix]` a bucket.
    pub fn open(url: Option<&str>, data_dir: &Path) -> Result<BlobStore, RegistryError> {
        let cache_dir = data_dir.join("cache");
        let local = |root: PathBuf, url: String| -> Result<BlobStore, RegistryError> {
            std::fs::create_dir_all(&root).map_err(|e| RegistryError::Io { path: root.display().to_string(), message: e.to_string() })?;
            let store = LocalFileSystem::new_with_prefix(&root).map_err(|e| store_err(&url, e))?;
            Ok(BlobStore { store: Arc::new(store), url, local_root: Some(root), cache_dir: cache_dir.clone() })
        };
        match url {
            None => local(data_dir.to_path_buf(), data_dir.display().to_string()),
            Some(u) if u.starts_with("file://") => {
                let parsed = url::Url::parse(u).map_err(|e| RegistryError::Config(format!("--object-store-url {u:?}: {e}")))?;
                let root =
                    parsed.to_file_path().map_err(|()| RegistryError::Config(format!("--object-store-url {u:?}: not an absolute path")))?;
                local(root, u.to_string())
            }
            Some(u) if u.starts_with("s3://") => {
                let parsed = url::Url::parse(u).map_err(|e| RegistryError::Config(format!("--object-store-url {u:?}: {e}")))?;
                let bucket = parsed.host_str().ok_or_else(|| RegistryError::Config(format!("--object-store-url {u:?}: no bucket")))?;
                let s3 = AmazonS3Builder::from_env()
                    .with_bucket_name(bucket)
                    .build()
                    .map_err(|e| RegistryError::Config(format!("--object-store-url {u:?}: {e}")))?;
                let prefix = parsed.path().trim_matches('/');
                let store: Arc<dyn ObjectStore> =
                    if prefix.is_empty() { Arc::new(s3) } else { Arc::new(object_store::prefix::PrefixStore::new(s3, prefix)) };
                Ok(BlobStore { store, url: u.to_string(), local_root: None, cache_dir })
            }
            Some(u) => Err(RegistryError::Config(format!("--object-store-url {u:?}: use file:///DIR or s3://BUCKET[/PREFIX]"))),
        }
    }

    /// The URL (or directory) the store was opened from.
    pub fn url(&self) -> &str {
        &self.url
    }

    /// Writes object `key` atomically (readers see all of it or none); durable on return.
    pub async fn put(&self, key: &str, bytes: Vec<u8>) -> Result<(), RegistryError> {
        if let Some(root) = &self.local_root {
            // A local directory: temporary sibling, fsync, rename (as every other local write).
            return write_file_atomically(&root.join(key), &bytes);
        }
        self.store.put(&ObjectPath::from(key), PutPayload::from(bytes)).await.map_err(|e| store_err(key, e))?;
        Ok(())
    }

    /// Writes object `key` atomically from what `write` streams, without holding it in memory:
    /// straight into a local store, or through a file in this replica's cache that is then
    /// uploaded in parts to a remote one (and kept as the cached copy).
    pub async fn put_streamed(
        &self,
        key: &str,
        write: impl FnOnce(&mut std::io::BufWriter<std::fs::File>) -> std::io::Result<()>,
    ) -> Result<(), RegistryError> {
        let Some(root) = &self.local_root else {
            let cached = self.cache_dir.join(key);
            write_atomically_with(&cached, write)?;
            return self.upload_file(key, &cached).await;
        };
        write_atomically_with(&root.join(key), write)
    }

    async fn upload_file(&self, key: &str, path: &Path) -> Result<(), RegistryError> {
        use tokio::io::AsyncWriteExt;
        let mut file = tokio::fs::File::open(path).await.map_err(|e| store_err(key, e))?;
        let mut upload = object_store::buffered::BufWriter::new(self.store.clone(), ObjectPath::from(key));
        tokio::io::copy(&mut file, &mut upload).await.map_err(|e| store_err(key, e))?;
        upload.shutdown().await.map_err(|e| store_err(key, e))
    }

    /// A local file holding object `key`: the object itself in a local store, else a fresh copy
    /// streamed from the remote store into this replica's cache (never whole in memory).
    pub async fn file(&self, key: &str) -> Result<PathBuf, RegistryError> {
        use futures_util::StreamExt;
        if let Some(root) = &self.local_root {
            let path = root.join(key);
            return match path.exists() {
                true => Ok(path),
                false => Err(RegistryError::Io { path: key.to_string(), message: "missing from the object store".into() }),
            };
        }
        let mut stream = self.store.get(&ObjectPath::from(key)).await.map_err(|e| store_err(key, e))?.into_stream();
        let path = self.cache_dir.join(key);
        let mut out = crate::util::atomic::StagedFile::create(&path).await.map_err(|e| store_err(key, e))?;
        while let Some(chunk) = stream.next().await {
            let chunk = chunk.map_err(|e| store_err(key, e))?;
            out.write_all(&chunk).await.map_err(|e| store_err(key, e))?;
        }
        out.commit().await.map_err(|e| store_err(key, e))?;
        Ok(path)
    }

    /// The bytes of object `key`.
    pub async fn get(&self, key: &str) -> Result<Vec<u8>, RegistryError> {
        let got = self.store.get(&ObjectPath::from(key)).await.map_err(|e| store_err(key, e))?;
        Ok(got.bytes().await.map_err(|e| store_err(key, e))?.to_vec())
    }

    /// The bytes of object `key`, or `None` when there is no such object.
    pub async fn get_optional(&self, key: &str) -> Result<Option<Vec<u8>>, RegistryError> {
        match self.store.get(&ObjectPath::from(key)).await {
            Ok(got) => Ok(Some(got.bytes().await.map_err(|e| store_err(key, e))?.to_vec())),
            Err(object_store::Error::NotFound { .. }) => Ok(None),
            Err(e) => Err(store_err(key, e)),
        }
    }

    /// Deletes object `key` (nothing when it does not exist).
    pub async fn delete(&self, key: &str) -> Result<(), RegistryError> {
        match self.store.delete(&ObjectPath::from(key)).await {
            Ok(()) | Err(object_store::Error::NotFound { .. }) => Ok(()),
            Err(e) => Err(store_err(key, e)),
        }
    }

    /// Whether the store answers (a missing probe object counts as answering).
    pub async fn ping(&self) -> bool {
        match self.store.head(&ObjectPath::from(".phaseshift-ping")).await {
            Ok(_) | Err(object_store::Error::NotFound { .. }) => true,
            Err(_) => false,
        }
    }

    /// A local file holding object `key`, whose SHA-256 is `sha256`: the object itself for a
    /// local store, else this replica's cached copy (fetched when missing or stale). Either way
    /// the file's hash is checked now; a mismatch in the store is refused with the key and both
    /// hashes.
    pub async fn verified_file(&self, key: &str, sha256: &str) -> Result<PathBuf, RegistryError> {
        let (path, from_store) = match &self.local_root {
            Some(root) => (root.join(key), true),
            None => (self.cache_dir.join(key), false),
        };
        let cached = tokio::task::spawn_blocking({
            let path = path.clone();
            move || std::fs::read(&path).ok().map(|b| sha256_hex(&b))
        })
        .await
        .map_err(|e| store_err(key, e))?;
        if cached.as_deref() == Some(sha256) {
            return Ok(path);
        }
        let corrupt = |got: &str| {
            RegistryError::Corrupt(format!(
                "object {key} in {}: its SHA-256 is {got}, the registry recorded {sha256}; refusing to load a corrupted object",
                self.url
            ))
        };
        if from_store {
            return Err(match cached {
                Some(got) => corrupt(&got),
                None => RegistryError::Io { path: path.display().to_string(), message: "missing from the object store".into() },
            });
        }
        let bytes = self.get(key).await?;
        let got = sha256_hex(&bytes);
        if got != sha256 {
            return Err(corrupt(&got));
        }
        write_file_atomically(&path, &bytes)?;
        Ok(path)
    }

    /// Where this replica keeps a file beside cached object `key` (e.g. a checkpoint's metadata
    /// written from the database), or the object's own path in a local store.
    pub fn local_path(&self, key: &str) -> PathBuf {
        self.local_root.as_ref().unwrap_or(&self.cache_dir).join(key)
    }
}
