//! Parts of a stored series, read without the rest. A series is stored as one value of
//! columns, each a contiguous run of little-endian f64 (see `columns.rs`), so any column's
//! samples `from..to` are one byte range. PostgreSQL returns a range with `substring()`.
//! SQLite's `substr()` would load the whole value first (an 80 MB series for a 300 KB plot
//! window), so on SQLite the range is read through its incremental blob I/O, which reads
//! only the pages that hold it (through a page cache of its own: no mapping of the file).

use super::{Pools, Store};
use crate::error::{ApiError, ApiResult};

/// A stored series, found by [`Store::series_location`]: its columns, its length, and where
/// its bytes are.
#[derive(Debug, Clone)]
pub struct SeriesLocation {
    pub names: Vec<String>,
    /// Samples in each column.
    pub rows: usize,
    /// The results row's rowid (SQLite; its blob is opened by rowid).
    rowid: i64,
    job: String,
}

impl SeriesLocation {
    /// The index of the column `name`, if the series has it.
    pub fn column(&self, name: &str) -> Option<usize> {
        self.names.iter().position(|n| n == name)
    }

    /// Bytes of the whole stored series [B].
    pub fn bytes(&self) -> u64 {
        (self.names.len() * self.rows * 8) as u64
    }

    fn range(&self, column: usize, from: usize, to: usize) -> (usize, usize) {
        ((column * self.rows + from) * 8, (to - from) * 8)
    }
}

impl Store {
    /// Where the series of a job's stored result is, or None when it has no result row.
    /// Reads its size, not its bytes; a stored value of the wrong size is refused here.
    pub async fn series_location(&self, id: &str) -> ApiResult<Option<SeriesLocation>> {
        let row: Option<(i64, String, i64, i64)> = match &self.pools {
            Pools::Sqlite { read, .. } => {
                sqlx::query_as(
                    "SELECT rowid, series_columns, series_len, length(series) FROM results WHERE job_id = $1",
                )
                .bind(id)
                .fetch_optional(read)
                .await?
            }
            Pools::Postgres(pool) => {
                sqlx::query_as(
                    "SELECT 0::bigint, series_columns, series_len, octet_length(series)::bigint FROM results WHERE job_id = $1",
                )
                .bind(id)
                .fetch_optional(pool)
                .await?
            }
        };
        let Some((rowid, columns, rows, bytes)) = row else {
            return Ok(None);
        };
        let names: Vec<String> = columns
            .split(',')
            .filter(|c| !c.is_empty())
            .map(String::from)
            .collect();
        let at = SeriesLocation {
            names,
            rows: rows as usize,
            rowid,
            job: id.to_string(),
        };
        if at.bytes() != bytes as u64 || bytes > i64::from(i32::MAX) {
            return Err(ApiError::Internal(format!(
                "series of job {id}: {bytes} bytes stored for {} columns of {rows}",
                at.names.len()
            )));
        }
        Ok(Some(at))
    }

    /// A reader of the parts of the series at `at`. On SQLite it holds one blob handle (and
    /// so one read transaction) on a thread of its own until dropped: SQLite finds an offset
    /// in a large value by following its chain of overflow pages, and only an open handle
    /// remembers the chain, so a fresh handle per part walked up to 20 000 pages each time.
    pub fn series_reader(&self, at: &SeriesLocation) -> SeriesReader {
        let inner = match &self.pools {
            Pools::Sqlite { blobs, .. } => Reader::Sqlite(blobs.open(at.rowid)),
            Pools::Postgres(pool) => Reader::Postgres(pool.clone()),
        };
        SeriesReader {
            at: at.clone(),
            inner,
        }
    }
}

/// Reads parts of one stored series (see [`Store::series_reader`]).
#[derive(Debug)]
pub struct SeriesReader {
    at: SeriesLocation,
    inner: Reader,
}

#[derive(Debug)]
enum Reader {
    Sqlite(tokio::sync::mpsc::Sender<BlobRequest>),
    Postgres(sqlx::PgPool),
}

/// Byte ranges to read, and where to send them.
type BlobRequest = (
    Vec<(usize, usize)>,
    tokio::sync::oneshot::Sender<ApiResult<Vec<Vec<u8>>>>,
);

impl SeriesReader {
    /// The samples `from..to` of each of `columns` (indices into the series' names), in
    /// that order.
    pub async fn part(
        &self,
        columns: &[usize],
        from: usize,
        to: usize,
    ) -> ApiResult<Vec<Vec<f64>>> {
        let at = &self.at;
        let to = to.min(at.rows);
        let from = from.min(to);
        if let Some(&c) = columns.iter().find(|&&c| c >= at.names.len()) {
            return Err(ApiError::Internal(format!(
                "series of job {}: no column {c}",
                at.job
            )));
        }
        let ranges: Vec<(usize, usize)> = columns.iter().map(|&c| at.range(c, from, to)).collect();
        let parts: Vec<Vec<u8>> = match &self.inner {
            Reader::Sqlite(requests) => {
                let gone = || ApiError::Internal("the series reader stopped".into());
                let (tx, rx) = tokio::sync::oneshot::channel();
                requests.send((ranges, tx)).await.map_err(|_| gone())?;
                rx.await.map_err(|_| gone())??
            }
            Reader::Postgres(pool) => {
                let mut parts: Vec<(i32, Vec<u8>)> = sqlx::query_as(
                    "SELECT n::int, substring(r.series FROM o FOR $3) FROM results r, \
                     unnest($2::int[]) WITH ORDINALITY AS u(o, n) WHERE r.job_id = $1",
                )
                .bind(&at.job)
                .bind(
                    ranges
                        .iter()
                        .map(|&(o, _)| o as i32 + 1)
                        .collect::<Vec<_>>(),
                )
                .bind(((to - from) * 8) as i32)
                .fetch_all(pool)
                .await?;
                parts.sort_unstable_by_key(|p| p.0);
                parts.into_iter().map(|p| p.1).collect()
            }
        };
        if parts.len() != columns.len() || parts.iter().any(|p| p.len() != (to - from) * 8) {
            return Err(ApiError::Internal(format!(
                "series of job {}: a part of samples {from}..{to} is missing or short",
                at.job
            )));
        }
        Ok(parts
            .iter()
            .map(|p| {
                p.chunks_exact(8)
                    .map(|b| f64::from_le_bytes(b.try_into().expect("8 bytes")))
                    .collect()
            })
            .collect())
    }
}

/// Read-only connections for SQLite's incremental blob I/O (rusqlite's safe API on the same
/// file; sqlx does not offer it). Opened when none is idle, kept up to [`IDLE_BLOB_READERS`];
/// how many are open at once is bounded by the read budget of the callers.
#[derive(Debug)]
pub(super) struct BlobReaders {
    path: std::path::PathBuf,
    idle: std::sync::Mutex<Vec<rusqlite::Connection>>,
}

const IDLE_BLOB_READERS: usize = 4;

impl BlobReaders {
    pub(super) fn new(path: &std::path::Path) -> BlobReaders {
        BlobReaders {
            path: path.to_path_buf(),
            idle: std::sync::Mutex::new(Vec::new()),
        }
    }

    /// A thread that holds a blob handle on the `series` of the results row `rowid` and
    /// answers byte ranges `(offset, length)` of it until the sender is dropped.
    fn open(self: &std::sync::Arc<Self>, rowid: i64) -> tokio::sync::mpsc::Sender<BlobRequest> {
        let (tx, mut rx) = tokio::sync::mpsc::channel::<BlobRequest>(1);
        let me = self.clone();
        tokio::task::spawn_blocking(move || {
            let conn = match me.connection() {
                Ok(c) => c,
                Err(e) => {
                    let msg = e.to_string();
                    while let Some((_, answer)) = rx.blocking_recv() {
                        let _ = answer.send(Err(ApiError::Internal(msg.clone())));
                    }
                    return;
                }
            };
            {
                let mut blob = conn
                    .blob_open("main", "results", "series", rowid, true)
                    .map_err(blob_error);
                while let Some((ranges, answer)) = rx.blocking_recv() {
                    let out = match &mut blob {
                        Ok(b) => read_ranges(b, &ranges),
                        Err(e) => Err(ApiError::Internal(e.to_string())),
                    };
                    let _ = answer.send(out);
                }
            }
            let mut idle = me.idle.lock().expect("blob readers lock");
            if idle.len() < IDLE_BLOB_READERS {
                idle.push(conn);
            }
        });
        tx
    }

    fn connection(&self) -> ApiResult<rusqlite::Connection> {
        if let Some(c) = self.idle.lock().expect("blob readers lock").pop() {
            return Ok(c);
        }
        let c = rusqlite::Connection::open_with_flags(
            &self.path,
            rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY | rusqlite::OpenFlags::SQLITE_OPEN_NO_MUTEX,
        )
        .map_err(blob_error)?;
        // Blob reads go once through their pages: a small cache is enough, and each open
        // reader would otherwise keep up to 2 MB of pages.
        c.execute_batch("PRAGMA cache_size = -256")
            .map_err(blob_error)?;
        Ok(c)
    }
}

fn read_ranges(
    blob: &rusqlite::blob::Blob<'_>,
    ranges: &[(usize, usize)],
) -> ApiResult<Vec<Vec<u8>>> {
    ranges
        .iter()
        .map(|&(offset, len)| {
            let mut buf = vec![0u8; len];
            blob.read_at_exact(&mut buf, offset).map_err(blob_error)?;
            Ok(buf)
        })
        .collect()
}

fn blob_error(e: rusqlite::Error) -> ApiError {
    ApiError::Internal(format!("reading a stored series: {e}"))
}
