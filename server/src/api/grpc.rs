//! gRPC front end: `colabsfm.v1.MapService` over tonic, served on the same port as REST.

use std::pin::Pin;
use std::time::Duration;

use colabsfm_proto::v1 as pb;
use colabsfm_proto::v1::map_service_server::MapService;
use tokio_stream::{Stream, StreamExt};
use tonic::{Request, Response, Status, Streaming};

use crate::app::{upload_too_large, App, BodySize, RegisterInput, Side, UploadInput};
use crate::convert;
use crate::domain::Principal;
use crate::error::ApiError;
use crate::ingest::{UploadData, UploadFormat};

/// The MapService implementation.
#[derive(Clone)]
pub struct GrpcService {
    app: App,
}

impl GrpcService {
    pub fn new(app: App) -> Self {
        Self { app }
    }

    async fn principal<T>(&self, req: &Request<T>) -> Result<Principal, Status> {
        let h = req
            .metadata()
            .get("authorization")
            .and_then(|v| v.to_str().ok());
        Ok(self.app.authenticate(h).await?)
    }

    fn side(
        &self,
        id: Option<String>,
        cloud: Option<pb::PackedCloud>,
        what: &str,
    ) -> Result<Side, ApiError> {
        match (id, cloud) {
            (Some(id), None) => Ok(Side::Map(id)),
            (None, Some(c)) => convert::cloud_from_packed(&c, self.app.config.limits.max_points)
                .map(Side::Cloud)
                .map_err(|e| match e {
                    convert::PackedError::TooManyPoints { .. } => {
                        ApiError::TooLarge(format!("{what}: {e}"))
                    }
                    other => ApiError::InvalidArgument(format!("{what}: {other}")),
                }),
            _ => Err(ApiError::InvalidArgument(format!(
                "{what}: give a map id or a cloud"
            ))),
        }
    }
}

type EventStream = Pin<Box<dyn Stream<Item = Result<pb::GraphEvent, Status>> + Send + 'static>>;

/// tonic reports a message that does not decode (bad wire format, a string that is not UTF-8)
/// as INTERNAL; it is the client's input, so INVALID_ARGUMENT with the same message.
pub(crate) fn undecodable_is_invalid(status: Status) -> Status {
    if status.code() == tonic::Code::Internal && status.message().starts_with(UNDECODABLE) {
        Status::invalid_argument(status.message())
    } else {
        status
    }
}

/// How tonic's prost codec starts the message of a decode failure.
pub(crate) const UNDECODABLE: &str = "failed to decode Protobuf message";

#[tonic::async_trait]
impl MapService for GrpcService {
    async fn upload_map(
        &self,
        request: Request<Streaming<pb::UploadMapRequest>>,
    ) -> Result<Response<pb::Map>, Status> {
        let p = self.principal(&request).await?;
        let _slot = self.app.upload_slot(&p.tenant_id)?;
        let idempotency_key = request
            .metadata()
            .get("idempotency-key")
            .map(|v| {
                v.to_str().map(str::to_string).map_err(|_| {
                    Status::invalid_argument("idempotency-key must be printable ASCII")
                })
            })
            .transpose()?;
        let limits = self.app.config.limits.clone();
        let mut stream = request.into_inner();
        let receive = async {
            let first = stream
                .message()
                .await
                .map_err(undecodable_is_invalid)?
                .ok_or_else(|| ApiError::InvalidArgument("empty upload stream".into()))?;
            let header = match first.msg {
                Some(pb::upload_map_request::Msg::Header(h)) => h,
                _ => {
                    return Err(ApiError::InvalidArgument(
                        "the first upload message must be a header".into(),
                    )
                    .into())
                }
            };
            let mut data = Vec::new();
            let mut chunks: u64 = 0;
            while let Some(m) = stream.message().await.map_err(undecodable_is_invalid)? {
                // Every message after the header counts, empty ones too: a stream of empty
                // messages is as long as a stream of chunks.
                chunks += 1;
                if chunks > limits.max_chunks {
                    return Err(ApiError::TooLarge(format!(
                        "upload has more than limits.max_chunks = {} messages after its header",
                        limits.max_chunks
                    ))
                    .into());
                }
                match m.msg {
                    Some(pb::upload_map_request::Msg::Chunk(c)) => {
                        let total = (data.len() + c.len()) as u64;
                        if total > limits.max_upload_bytes {
                            return Err(upload_too_large(
                                BodySize::AtLeast(total),
                                limits.max_upload_bytes,
                            )
                            .into());
                        }
                        data.extend_from_slice(&c);
                    }
                    Some(pb::upload_map_request::Msg::Header(_)) => {
                        return Err(ApiError::InvalidArgument(
                            "a second header in the upload stream".into(),
                        )
                        .into())
                    }
                    None => {}
                }
            }
            Ok::<_, Status>((header, data))
        };
        let (header, data) =
            tokio::time::timeout(Duration::from_secs_f64(limits.request_timeout_s), receive)
                .await
                .map_err(|_| {
                    Status::from(ApiError::TooLarge(format!(
                        "upload took longer than limits.request_timeout_s = {} s",
                        limits.request_timeout_s
                    )))
                })??;
        if pb::MapFormat::try_from(header.format).is_err() {
            return Err(Status::from(ApiError::InvalidArgument(format!(
                "UploadHeader.format = {} is not a MapFormat (0: detect from the bytes, 1 PLY, \
                 2 COLMAP tar, 3 packed)",
                header.format
            ))));
        }
        let input = UploadInput {
            name: header.name,
            data: UploadData::Bytes {
                format: UploadFormat::from_pb(header.format),
                data,
            },
            auto_merge: header.options.and_then(|o| o.auto_merge),
            idempotency_key,
            labels: header.labels,
            geo: header.geo,
            device_frame: header.device_frame,
        };
        Ok(Response::new(self.app.upload(&p, input).await?))
    }

    async fn get_map(
        &self,
        request: Request<pb::GetMapRequest>,
    ) -> Result<Response<pb::Map>, Status> {
        let p = self.principal(&request).await?;
        Ok(Response::new(
            self.app.get_map(&p, &request.get_ref().id).await?,
        ))
    }

    async fn list_maps(
        &self,
        request: Request<pb::ListMapsRequest>,
    ) -> Result<Response<pb::ListMapsResponse>, Status> {
        let p = self.principal(&request).await?;
        Ok(Response::new(
            self.app.list_maps(&p, request.get_ref()).await?,
        ))
    }

    async fn update_map(
        &self,
        request: Request<pb::UpdateMapRequest>,
    ) -> Result<Response<pb::Map>, Status> {
        let p = self.principal(&request).await?;
        Ok(Response::new(
            self.app.update_map(&p, request.get_ref()).await?,
        ))
    }

    async fn delete_map(
        &self,
        request: Request<pb::DeleteMapRequest>,
    ) -> Result<Response<pb::DeleteMapResponse>, Status> {
        let p = self.principal(&request).await?;
        Ok(Response::new(
            self.app.delete_map(&p, &request.get_ref().id).await?,
        ))
    }

    async fn register(
        &self,
        request: Request<pb::RegisterRequest>,
    ) -> Result<Response<pb::RegisterResponse>, Status> {
        let p = self.principal(&request).await?;
        let r = request.into_inner();
        // Inline clouds are uploads: they take an upload slot while they are parsed and queued.
        let inline = matches!(r.source, Some(pb::register_request::Source::SourceCloud(_)))
            || matches!(r.target, Some(pb::register_request::Target::TargetCloud(_)));
        let _slot = if inline {
            Some(self.app.upload_slot(&p.tenant_id)?)
        } else {
            None
        };
        let (sid, scloud) = match r.source {
            Some(pb::register_request::Source::SourceMapId(id)) => (Some(id), None),
            Some(pb::register_request::Source::SourceCloud(c)) => (None, Some(c)),
            None => (None, None),
        };
        let (tid, tcloud) = match r.target {
            Some(pb::register_request::Target::TargetMapId(id)) => (Some(id), None),
            Some(pb::register_request::Target::TargetCloud(c)) => (None, Some(c)),
            None => (None, None),
        };
        let input = RegisterInput {
            source: self.side(sid, scloud, "source")?,
            target: self.side(tid, tcloud, "target")?,
            mode: Some(r.mode),
            method: Some(r.method),
            run_async: r.r#async,
            frames: [r.source_frame, r.target_frame],
        };
        Ok(Response::new(self.app.register(&p, input).await?.to_pb()))
    }

    async fn get_registration(
        &self,
        request: Request<pb::GetRegistrationRequest>,
    ) -> Result<Response<pb::Registration>, Status> {
        let p = self.principal(&request).await?;
        Ok(Response::new(
            self.app.get_registration(&p, &request.get_ref().id).await?,
        ))
    }

    async fn get_graph(
        &self,
        request: Request<pb::GetGraphRequest>,
    ) -> Result<Response<pb::GetGraphResponse>, Status> {
        let p = self.principal(&request).await?;
        Ok(Response::new(
            self.app
                .graphs(&p, Some(&request.get_ref().tenant_id))
                .await?,
        ))
    }

    type WatchGraphStream = EventStream;

    async fn watch_graph(
        &self,
        request: Request<pb::WatchGraphRequest>,
    ) -> Result<Response<Self::WatchGraphStream>, Status> {
        let p = self.principal(&request).await?;
        let events = crate::app::watch_graph(self.app.clone(), &p, None).await?;
        Ok(Response::new(Box::pin(
            events.map(|e| e.map_err(Status::from)),
        )))
    }

    async fn get_job(
        &self,
        request: Request<pb::GetJobRequest>,
    ) -> Result<Response<pb::Job>, Status> {
        let p = self.principal(&request).await?;
        Ok(Response::new(
            self.app.get_job(&p, &request.get_ref().id).await?,
        ))
    }

    async fn list_jobs(
        &self,
        request: Request<pb::ListJobsRequest>,
    ) -> Result<Response<pb::ListJobsResponse>, Status> {
        let p = self.principal(&request).await?;
        Ok(Response::new(
            self.app.list_jobs(&p, request.get_ref()).await?,
        ))
    }
}
