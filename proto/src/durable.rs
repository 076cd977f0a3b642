//! Durable file writes shared by every process: write a temp file, fsync, rename, fsync
//! the folder. A crash leaves the old file or the new one, never half of one.
use std::io::Write;
use std::path::Path;

/// Writes `bytes` to `path` atomically.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    let dir = match path.parent() {
        Some(d) if !d.as_os_str().is_empty() => d,
        _ => Path::new("."),
    };
    std::fs::create_dir_all(dir)?;
    let name = path.file_name().and_then(|n| n.to_str()).unwrap_or("file");
    let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
    {
        let mut f = std::fs::File::create(&tmp)?;
        f.write_all(bytes)?;
        f.sync_all()?;
    }
    std::fs::rename(&tmp, path)?;
    std::fs::File::open(dir)?.sync_all()
}

/// Deletes the temp files of writes a crash cut short (`.NAME.tmp-PID`, see
/// [`write_atomic`]) in `dir`; returns how many. Call it when a process opens its folder.
pub fn sweep_temps(dir: &Path) -> usize {
    let Ok(entries) = std::fs::read_dir(dir) else { return 0 };
    entries
        .flatten()
        .filter(|f| {
            let name = f.file_name().to_string_lossy().into_owned();
            name.starts_with('.') && name.contains(".tmp-") && f.path().is_file()
        })
        .filter(|f| std::fs::remove_file(f.path()).is_ok())
        .count()
}
