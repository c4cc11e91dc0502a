//! `colabsfm admin`: tenants and API keys, straight on the store (no server needed).
//!
//! Keys are printed once on stdout (their public id on stderr); the store keeps only their
//! SHA-256. Keys are listed and revoked by id; a key may carry an expiry. Rotating a key is
//! creating a second one, moving clients to it, and revoking the first.

use anyhow::Context;

use crate::config::{Config, ConfigFlags};
use crate::store::{now_ms, Role, Store};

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
}

/// Runs an admin command (async: call it inside a tokio runtime).
pub async fn run(args: AdminArgs) -> anyhow::Result<()> {
    let config = Config::load(&args.config, std::env::vars(), &[])?;
    let url = config.database_url();
    let store = Store::open(&url)
        .await
        .with_context(|| format!("cannot open the store {url}"))?;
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
                "checked {} maps, {} registrations, {} jobs: {} violations",
                checked.maps,
                checked.registrations,
                checked.jobs,
                bad.len()
            );
            anyhow::ensure!(bad.is_empty(), "the store has {} violations", bad.len());
        }
        AdminCommand::ListTenants => {
            for t in store.list_tenants().await? {
                println!("{}\t{}", t.id, t.name);
            }
        }
    }
    Ok(())
}
