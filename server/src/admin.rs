//! `colabsfm admin`: tenants and API keys, checks, backup and restore, straight on the store
//! (no server needed; `backup` also runs beside a running server).
//!
//! Keys are printed once on stdout (their public id on stderr); the store keeps only their
//! SHA-256. Keys are listed and revoked by id; a key may carry an expiry. Rotating a key is
//! creating a second one, moving clients to it, and revoking the first.

use std::path::{Path, PathBuf};

use anyhow::Context;

use crate::config::{Config, ConfigFlags};
use crate::domain::Role;
use crate::store::{create_private, database_path, now_ms, Store};
use model::merge::descriptor::GlobalDescriptor;
use model::merge::retrieval::Vocabulary;

/// Arguments of `colabsfm admin`.
#[derive(Debug, Clone, clap::Args)]
pub struct AdminArgs {
    #[command(flatten)]
    pub config: ConfigFlags,
    #[command(subcommand)]
    pub command: AdminCommand,
}

#[derive(Debug, Clone, clap::Subcommand)]
pub enum AdminCommand {
    /// Create a tenant; prints its id.
    CreateTenant { name: String },
    /// Create an API key for a tenant; prints the key (shown only this once).
    CreateKey {
        /// Tenant name.
        tenant: String,
        /// An operator key reads every tenant's graph, maps, registrations and jobs, and writes
        /// nothing unless `--grant-write` is given.
        #[arg(long)]
        operator: bool,
        /// Let an operator key also upload, delete and register (in its own tenant).
        #[arg(long, requires = "operator")]
        grant_write: bool,
        /// A user key that reads its tenant and writes nothing.
        #[arg(long, conflicts_with = "operator")]
        read_only: bool,
        /// Free-form label stored with the key.
        #[arg(long, default_value = "")]
        label: String,
        /// Create the tenant when it does not exist.
        #[arg(long)]
        create_tenant: bool,
        /// The key stops working after this many days (fractions allowed; default: never).
        #[arg(long, value_name = "DAYS")]
        expires_in_days: Option<f64>,
    },
    /// Revoke an API key, by its id (`admin list-keys`) or its value.
    RevokeKey { key: String },
    /// List API keys: id, tenant, role, access, label, created, expires, state (never the key).
    ListKeys {
        /// Only this tenant's keys.
        #[arg(long)]
        tenant: Option<String>,
    },
    /// List tenants (id, name).
    ListTenants,
    /// Check the stored data (SQLite integrity and foreign keys, every map's geometry, jobs);
    /// prints each violation and exits non-zero when there is one. Reads all geometry.
    Check,
    /// Write a consistent copy of the database to a new file while the server keeps running,
    /// then check the copy as `check` does.
    Backup {
        /// The backup file; it must not exist.
        #[arg(long)]
        out: PathBuf,
    },
    /// Restore a backup as this configuration's database, which must not exist yet (stop the
    /// server and move the old database, with its `-wal` and `-shm` files, away first). The
    /// backup is checked before anything is written.
    Restore {
        /// A file written by `admin backup`.
        #[arg(long)]
        from: PathBuf,
    },
    /// Recompute the descriptors (global shape and place words) of maps whose words are
    /// missing or were counted under another vocabulary than this build's, e.g. maps stored
    /// before place words existed; the server may keep running (its descriptor cache sees the
    /// new ones). A map whose geometry cannot be read is named and skipped.
    Redescribe {
        /// Every map, not only those without this build's words.
        #[arg(long)]
        all: bool,
    },
}

/// Runs an admin command (async: call it inside a tokio runtime).
pub async fn run(args: AdminArgs) -> anyhow::Result<()> {
    let config = Config::load(&args.config, std::env::vars(), &[])?;
    let url = config.database_url();
    if let AdminCommand::Restore { from } = &args.command {
        return restore(from, &url).await;
    }
    let store = Store::open_configured(&url, &config.storage.objects)
        .await
        .with_context(|| format!("cannot open the store {}", crate::store::redacted(&url)))?;
    let result = command(&store, args.command).await;
    store.close().await;
    result
}

async fn command(store: &Store, cmd: AdminCommand) -> anyhow::Result<()> {
    match cmd {
        AdminCommand::CreateTenant { name } => {
            anyhow::ensure!(!name.trim().is_empty(), "tenant name is empty");
            let t = store.create_tenant(name.trim()).await?;
            println!("{}", t.id);
        }
        AdminCommand::CreateKey {
            tenant,
            operator,
            grant_write,
            read_only,
            label,
            create_tenant,
            expires_in_days,
        } => {
            let expires_at = match expires_in_days {
                None => None,
                Some(d) if d.is_finite() && d > 0.0 && d <= 36_500.0 => {
                    Some(now_ms() + (d * 86_400_000.0) as i64)
                }
                Some(d) => anyhow::bail!("--expires-in-days must be in (0, 36500], got {d}"),
            };
            let t = match store.tenant_by_name(&tenant).await? {
                Some(t) => t,
                None if create_tenant => store.create_tenant(&tenant).await?,
                None => anyhow::bail!("no tenant named {tenant:?} (use --create-tenant)"),
            };
            let (role, can_write) = match operator {
                true => (Role::Operator, grant_write),
                false => (Role::User, !read_only),
            };
            let k = store
                .create_key(&t.id, role, can_write, &label, expires_at)
                .await?;
            eprintln!("key id {}", k.id);
            println!("{}", k.key);
        }
        AdminCommand::RevokeKey { key } => {
            anyhow::ensure!(
                store.revoke_key(&key).await?,
                "no such key (or already revoked)"
            );
            println!("revoked");
        }
        AdminCommand::ListKeys { tenant } => {
            let tenant_id = match &tenant {
                Some(name) => Some(
                    store
                        .tenant_by_name(name)
                        .await?
                        .with_context(|| format!("no tenant named {name:?}"))?
                        .id,
                ),
                None => None,
            };
            println!("id\ttenant\trole\taccess\tlabel\tcreated_ms\texpires_ms\tstate");
            let now = now_ms();
            for k in store.list_keys(tenant_id.as_deref()).await? {
                let state = match (k.revoked, k.expires_at) {
                    (true, _) => "revoked",
                    (false, Some(t)) if t <= now => "expired",
                    _ => "active",
                };
                println!(
                    "{}\t{}\t{}\t{}\t{}\t{}\t{}\t{state}",
                    k.id,
                    k.tenant,
                    k.role.as_str(),
                    if k.can_write {
                        "read-write"
                    } else {
                        "read-only"
                    },
                    k.label,
                    k.created_at,
                    k.expires_at.map_or("never".to_string(), |t| t.to_string()),
                );
            }
        }
        AdminCommand::Check => {
            let (bad, checked) = store.check().await?;
            for b in &bad {
                println!("violation: {b}");
            }
            println!(
                "checked {} maps, {} registrations, {} jobs: {} violations ({} damaged maps)",
                checked.maps,
                checked.registrations,
                checked.jobs,
                bad.len(),
                checked.damaged_maps
            );
            anyhow::ensure!(bad.is_empty(), "the store has {} violations", bad.len());
        }
        AdminCommand::ListTenants => {
            for t in store.list_tenants().await? {
                println!("{}\t{}", t.id, t.name);
            }
        }
        AdminCommand::Backup { out } => {
            store
                .backup(&out)
                .await
                .with_context(|| format!("cannot back up to {}", out.display()))?;
            let copy = checked_copy(&out).await?;
            println!("backup {}: {copy}", out.display());
        }
        AdminCommand::Redescribe { all } => redescribe(store, all).await?,
        // `run` restores before opening a store: the target database must not exist.
        AdminCommand::Restore { .. } => anyhow::bail!("restore runs without an open store"),
    }
    Ok(())
}

/// `admin redescribe`: every tenant's maps, one at a time (one map's geometry and one
/// tenant's descriptors in memory).
async fn redescribe(store: &Store, all: bool) -> anyhow::Result<()> {
    let vocabulary = Vocabulary::bundled();
    let (mut done, mut current, mut damaged) = (0usize, 0usize, 0usize);
    for tenant in store.list_tenants().await? {
        for (id, stored) in store.map_descriptors(&tenant.id).await? {
            let parsed = serde_json::from_str::<GlobalDescriptor>(&stored).ok();
            if !all && parsed.is_some_and(|d| d.words_under(vocabulary).is_some()) {
                current += 1;
                continue;
            }
            let cloud = match store.load_cloud(&tenant.id, &id).await {
                Ok(Some(cloud)) => cloud,
                Ok(None) => continue,
                Err(e) => {
                    println!("damaged: map {id} of tenant {}: {e}", tenant.name);
                    damaged += 1;
                    continue;
                }
            };
            let descriptor =
                tokio::task::spawn_blocking(move || GlobalDescriptor::compute(&cloud)).await?;
            store
                .set_descriptor(&tenant.id, &id, &serde_json::to_string(&descriptor)?)
                .await?;
            done += 1;
        }
    }
    println!(
        "redescribed {done} maps; {current} already had this build's words; {damaged} damaged"
    );
    Ok(())
}

/// Opens a backup file and checks it as `admin check` does; a summary of what it holds.
async fn checked_copy(path: &Path) -> anyhow::Result<String> {
    let url = format!("sqlite://{}", path.display());
    let copy = Store::open(&url)
        .await
        .with_context(|| format!("cannot open the backup {}", path.display()))?;
    let result = copy.check().await;
    copy.close().await;
    let (bad, checked) = result?;
    // A damaged map row (one map's geometry) is named and carried: it does not make the copy
    // unusable for every other map. A violation of the store's own is fatal.
    let damaged_only = checked.only_damaged_maps(&bad);
    for b in &bad {
        let kind = if damaged_only { "damaged" } else { "violation" };
        println!("{kind}: {b}");
    }
    anyhow::ensure!(damaged_only, "the backup has {} violations", bad.len());
    let bytes = std::fs::metadata(path).map_or(0, |m| m.len());
    let verdict = if bad.is_empty() {
        "no violations".to_string()
    } else {
        format!(
            "{} damaged maps (named above; every other map is sound)",
            checked.damaged_maps
        )
    };
    Ok(format!(
        "{} maps, {} registrations, {} jobs, {bytes} bytes, {verdict}",
        checked.maps, checked.registrations, checked.jobs
    ))
}

/// `admin restore`: checks the backup `from`, then copies it to the database file of `url`
/// (through a temporary file in the same folder and a rename), which must not exist.
async fn restore(from: &Path, url: &str) -> anyhow::Result<()> {
    let target = database_path(url).with_context(|| format!("{url} is not a database file"))?;
    anyhow::ensure!(from.is_file(), "{} is not a backup file", from.display());
    let sidecar = |p: &Path, suffix: &str| PathBuf::from(format!("{}{suffix}", p.display()));
    for p in [
        target.clone(),
        sidecar(&target, "-wal"),
        sidecar(&target, "-shm"),
    ] {
        anyhow::ensure!(
            !p.exists(),
            "{} exists: stop the server and move the old database away before restoring",
            p.display()
        );
    }
    // Check a private copy, so that the backup file itself is never written (opening a store
    // applies pending migrations).
    let staging = sidecar(&target, ".restoring");
    anyhow::ensure!(
        !staging.exists(),
        "{} exists (an interrupted restore?)",
        staging.display()
    );
    // Owner-only folder and file, as the store creates its own; the copy then takes the
    // backup's mode, so it is set again.
    create_private(&staging)?;
    std::fs::copy(from, &staging).with_context(|| format!("cannot copy {}", from.display()))?;
    #[cfg(unix)]
    std::fs::set_permissions(
        &staging,
        std::os::unix::fs::PermissionsExt::from_mode(0o600),
    )?;
    let summary = match checked_copy(&staging).await {
        Ok(s) => s,
        Err(e) => {
            let _ = std::fs::remove_file(&staging);
            return Err(e.context(format!("{} is not a usable backup", from.display())));
        }
    };
    // Closing the check's store checkpoints its WAL into the file: nothing may be left beside
    // it when the file moves.
    for suffix in ["-wal", "-shm"] {
        let p = sidecar(&staging, suffix);
        anyhow::ensure!(!p.exists(), "{} was left behind by the check", p.display());
    }
    std::fs::File::open(&staging)?.sync_all()?;
    std::fs::rename(&staging, &target)
        .with_context(|| format!("cannot move the restored database to {}", target.display()))?;
    println!(
        "restored {} from {}: {summary}",
        target.display(),
        from.display()
    );
    Ok(())
}
