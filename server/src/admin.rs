//! `colabsfm admin`: tenants and API keys, straight on the store (no server needed).
//!
//! Keys are printed once on stdout; the store keeps only their SHA-256.

use anyhow::Context;

use crate::config::{Config, ConfigFlags};
use crate::store::{Role, Store};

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
        /// An operator key also reads every tenant's graph.
        #[arg(long)]
        operator: bool,
        /// Free-form label stored with the key.
        #[arg(long, default_value = "")]
        label: String,
        /// Create the tenant when it does not exist.
        #[arg(long)]
        create_tenant: bool,
    },
    /// Revoke an API key.
    RevokeKey { key: String },
    /// List tenants (id, name).
    ListTenants,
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
            label,
            create_tenant,
        } => {
            let t = match store.tenant_by_name(&tenant).await? {
                Some(t) => t,
                None if create_tenant => store.create_tenant(&tenant).await?,
                None => anyhow::bail!("no tenant named {tenant:?} (use --create-tenant)"),
            };
            let role = if operator { Role::Operator } else { Role::User };
            println!("{}", store.create_key(&t.id, role, &label).await?);
        }
        AdminCommand::RevokeKey { key } => {
            anyhow::ensure!(store.revoke_key(&key).await?, "no such key");
            println!("revoked");
        }
        AdminCommand::ListTenants => {
            for t in store.list_tenants().await? {
                println!("{}\t{}", t.id, t.name);
            }
        }
    }
    Ok(())
}
