//! Who may touch a domain's files.
//!
//! iceoryx2 0.10 creates every file of a domain owner-only (`0600`, directories `0750`) except
//! one: the domain's management segment (`/dev/shm/<domain>_<hash>_node.<version>.global_mgmt`),
//! which it makes world-writable. Anyone on the host could then corrupt it and make every new
//! node of the domain fail. Before and after each node is created, [`secure`] makes that file
//! owner-only and refuses a domain whose file belongs to another user (planted before the first
//! scv process ran); [`diagnose`] names the file behind an iceoryx2 failure that is a
//! permission problem; [`remove_abandoned_service_configs`] removes what a process killed in
//! the middle of creating a service left, which would make every later creator of that service
//! fail with `HangsInCreation`.

use std::os::unix::fs::{MetadataExt, PermissionsExt};
use std::path::{Path, PathBuf};

use crate::ipc::error::IpcError;

/// Where iceoryx2 0.10 keeps a domain's shared memory on Linux.
pub const SHM_DIR: &str = "/dev/shm";
/// iceoryx2 0.10's default root directory (node and service files).
pub const ROOT_DIR: &str = "/tmp/iceoryx2";

/// The effective user id of this process (the owner of `/proc/self`).
fn effective_uid() -> Option<u32> {
    std::fs::metadata("/proc/self").ok().map(|m| m.uid())
}

/// Whether `name` is the management segment of `domain` (`<domain>_<40 hex>_node.*.global_mgmt`).
fn is_management_file(name: &str, domain: &str) -> bool {
    let Some(rest) = name.strip_prefix(domain).and_then(|r| r.strip_prefix('_')) else {
        return false;
    };
    let Some((hash, tail)) = rest.as_bytes().split_at_checked(40) else {
        return false;
    };
    hash.iter().all(u8::is_ascii_hexdigit)
        && tail.starts_with(b"_node.")
        && tail.ends_with(b".global_mgmt")
}

/// The management segments of `domain` now in [`SHM_DIR`].
pub fn management_files(domain: &str) -> Vec<PathBuf> {
    let Ok(entries) = std::fs::read_dir(SHM_DIR) else {
        return Vec::new();
    };
    entries
        .flatten()
        .filter(|e| is_management_file(&e.file_name().to_string_lossy(), domain))
        .map(|e| e.path())
        .collect()
}

/// Makes `domain`'s management segment owner-only; refuses it when another user owns it.
pub fn secure(domain: &str) -> Result<(), IpcError> {
    let Some(uid) = effective_uid() else {
        return Ok(());
    };
    for path in management_files(domain) {
        let Ok(meta) = std::fs::symlink_metadata(&path) else {
            continue;
        };
        if meta.uid() != uid || !meta.file_type().is_file() {
            return Err(IpcError::ForeignDomainFile {
                domain: domain.to_owned(),
                path,
                owner_uid: meta.uid(),
                mode: meta.mode() & 0o7777,
            });
        }
        if meta.mode() & 0o077 != 0 {
            std::fs::set_permissions(&path, std::fs::Permissions::from_mode(0o600)).map_err(
                |source| IpcError::DomainPermissions {
                    domain: domain.to_owned(),
                    path: path.clone(),
                    source,
                },
            )?;
        }
    }
    Ok(())
}

/// Service files of `domain` that a process began to create and never finished.
///
/// iceoryx2 0.10 marks a file as being created by its permissions, and makes it final when
/// done: a service's static configuration (`<root>/services/<domain>_<hash>.service`) is `0600`
/// while written and `0400` after, its dynamic configuration (`/dev/shm/<domain>_*.dynamic`)
/// `0200` while written and `0600` after. A process killed in between leaves the mark, and every
/// later process that opens or creates the service waits for it: `HangsInCreation` after a
/// second for a static configuration, forever for a dynamic one (iceoryx2 retries the open
/// without a deadline). Such files last modified more than `older_than` ago (a live creator
/// finishes within milliseconds) and owned by this process's user are removed, after which
/// iceoryx2 treats the service as corrupted, removes the rest and creates it again; returns the
/// paths removed. Other users' files and complete ones are left alone.
pub fn remove_abandoned_service_configs(
    domain: &str,
    older_than: std::time::Duration,
) -> Vec<PathBuf> {
    let Some(uid) = effective_uid() else {
        return Vec::new();
    };
    let prefix = format!("{domain}_");
    let mut removed = Vec::new();
    let places = [
        (Path::new(ROOT_DIR).join("services"), ".service", 0o600),
        (PathBuf::from(SHM_DIR), ".dynamic", 0o200),
    ];
    for (dir, suffix, in_creation_mode) in places {
        let Ok(entries) = std::fs::read_dir(&dir) else {
            continue;
        };
        for entry in entries.flatten() {
            let name = entry.file_name().to_string_lossy().into_owned();
            if !(name.starts_with(&prefix) && name.ends_with(suffix)) {
                continue;
            }
            let path = entry.path();
            let Ok(meta) = std::fs::symlink_metadata(&path) else {
                continue;
            };
            let abandoned = meta.file_type().is_file()
                && meta.uid() == uid
                && meta.mode() & 0o777 == in_creation_mode
                && meta
                    .modified()
                    .ok()
                    .and_then(|t| t.elapsed().ok())
                    .is_some_and(|age| age > older_than);
            if abandoned && std::fs::remove_file(&path).is_ok() {
                removed.push(path);
            }
        }
    }
    removed
}

/// A sentence naming the file or directory of `domain` this process may not use, if any: what
/// an iceoryx2 `InternalError` or `InsufficientPermissions` at node creation usually means.
pub fn diagnose(domain: &str) -> Option<String> {
    let uid = effective_uid()?;
    let foreign = |path: &Path| {
        let meta = std::fs::symlink_metadata(path).ok()?;
        let mode = meta.mode() & 0o7777;
        let others_may_write = mode & 0o002 != 0;
        (meta.uid() != uid && uid != 0 && !others_may_write).then(|| {
            format!(
                "permission denied: {} belongs to uid {} (mode {mode:04o}) and this process runs as uid {uid}; \
                 the processes of a domain must run as one user (use that user, or another --domain)",
                path.display(),
                meta.uid()
            )
        })
    };
    let root = Path::new(ROOT_DIR);
    foreign(root)
        .or_else(|| foreign(&root.join("nodes")))
        .or_else(|| foreign(&root.join("services")))
        .or_else(|| {
            let prefix = format!("{domain}_");
            std::fs::read_dir(SHM_DIR).ok()?.flatten().find_map(|e| {
                let name = e.file_name().to_string_lossy().into_owned();
                name.starts_with(&prefix)
                    .then(|| foreign(&e.path()))
                    .flatten()
            })
        })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn recognises_only_its_own_domains_management_file() {
        let hash = "9204dd183d1c4d8e1ff592a30766ffa6765aa8b5";
        assert!(is_management_file(
            &format!("scv_{hash}_node.0_10_0.global_mgmt"),
            "scv"
        ));
        // Another domain whose name starts with this one's.
        assert!(!is_management_file(
            &format!("scv_x_{hash}_node.0_10_0.global_mgmt"),
            "scv"
        ));
        assert!(!is_management_file(
            &format!("scv_{hash}_node.0_10_0.data"),
            "scv"
        ));
        assert!(!is_management_file("scv_", "scv"));
    }
}
