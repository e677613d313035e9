// ViSP client of `jaxvs serve` (see PROTOCOL.md).
//
// A simulated eye-in-hand camera (vpSimulatorCamera) looks at the server's object: ViSP projects
// the object's model keypoints (vpPoint), the client sends them as a "frame" request over ZeroMQ
// (REQ socket, multipart: one JSON header), applies the returned camera twist [v, w] in the
// camera frame, and prints the final pose error against the server's desired pose T_cdo.
//
// With --teach tx ty tz tux tuy tuz, the desired pose is taught by showing first, as on a real
// cell where it is not known as a matrix: the camera is put at the server's T_cdo displaced by
// that offset (the "shown" pose), the client sends "teach" requests (the server's teach_frames
// of them) while it is held there, the server's own estimate becomes its T_cdo, and the final
// error is then measured against the shown pose.
//
// On a real Franka, replace vpSimulatorCamera by vpRobotFranka (same setVelocity(CAMERA_FRAME, v)
// call) and the projected points by your keypoint detector's output, or send the image instead.
//
// Usage: visp_client [--endpoint tcp://127.0.0.1:5555] [--frames 600] [--noise-px 0.5]
//                    [--initial tx ty tz tux tuy tuz] [--tolerance-mm 1] [--tolerance-deg 0.5]
//                    [--teach tx ty tz tux tuy tuz]
// Exit status: 0 when the final error is within the tolerances, 1 otherwise, 2 on a
// communication error.

#include <visp3/core/vpCameraParameters.h>
#include <visp3/core/vpColVector.h>
#include <visp3/core/vpHomogeneousMatrix.h>
#include <visp3/core/vpMeterPixelConversion.h>
#include <visp3/core/vpPoint.h>
#include <visp3/core/vpThetaUVector.h>
#include <visp3/robot/vpSimulatorCamera.h>
#include <zmq.h>

#include <nlohmann/json.hpp>

#include <chrono>
#include <cmath>
#include <cstdio>
#include <cstdlib>
#include <cstring>
#include <random>
#include <stdexcept>
#include <string>
#include <vector>

using json = nlohmann::json;

namespace {

class Link {
 public:
  Link(const std::string &endpoint, int timeout_ms) : ctx_(zmq_ctx_new()) {
    sock_ = zmq_socket(ctx_, ZMQ_REQ);
    int linger = 0;
    zmq_setsockopt(sock_, ZMQ_LINGER, &linger, sizeof linger);
    zmq_setsockopt(sock_, ZMQ_RCVTIMEO, &timeout_ms, sizeof timeout_ms);
    if (zmq_connect(sock_, endpoint.c_str()) != 0)
      throw std::runtime_error("cannot connect to " + endpoint + ": " + zmq_strerror(zmq_errno()));
  }
  ~Link() {
    zmq_close(sock_);
    zmq_ctx_term(ctx_);
  }
  json request(const json &header) {
    const std::string out = header.dump();
    if (zmq_send(sock_, out.data(), out.size(), 0) < 0)
      throw std::runtime_error(std::string("send: ") + zmq_strerror(zmq_errno()));
    zmq_msg_t msg;
    zmq_msg_init(&msg);
    if (zmq_msg_recv(&msg, sock_, 0) < 0) {
      zmq_msg_close(&msg);
      throw std::runtime_error(std::string("no reply: ") + zmq_strerror(zmq_errno()));
    }
    std::string in(static_cast<char *>(zmq_msg_data(&msg)), zmq_msg_size(&msg));
    zmq_msg_close(&msg);
    return json::parse(in);
  }

 private:
  void *ctx_;
  void *sock_;
};

vpHomogeneousMatrix to_visp(const json &T) {
  vpHomogeneousMatrix M;
  for (unsigned i = 0; i < 4; ++i)
    for (unsigned j = 0; j < 4; ++j) M[i][j] = T.at(i).at(j).get<double>();
  return M;
}

// A pose near cdMo: the object at t (m) in the camera, plus cdMo's own translation when
// `relative`, its orientation in the camera that of cdMo turned by theta-u (rad).
vpHomogeneousMatrix displaced(const vpHomogeneousMatrix &cdMo, const double o[6], bool relative) {
  vpTranslationVector t(o[0], o[1], o[2]);
  if (relative) t = t + cdMo.getTranslationVector();
  vpHomogeneousMatrix cMo(t, vpRotationMatrix(vpThetaUVector(o[3], o[4], o[5])) * cdMo.getRotationMatrix());
  return cMo;
}

// The projected model keypoints (px) of the camera at cMo, with noise, and their covariances.
void keypoints(std::vector<vpPoint> &points, const vpHomogeneousMatrix &cMo, const vpCameraParameters &cam,
               std::mt19937 &rng, std::normal_distribution<double> &noise, double var, json &kp, json &cov) {
  kp = json::array();
  cov = json::array();
  for (auto &P : points) {
    P.track(cMo);
    double u, w;
    vpMeterPixelConversion::convertPoint(cam, P.get_x(), P.get_y(), u, w);
    kp.push_back({u + noise(rng), w + noise(rng)});
    cov.push_back({{var, 0.0}, {0.0, var}});
  }
}

double now_seconds() {
  using namespace std::chrono;
  return duration<double>(system_clock::now().time_since_epoch()).count();
}

}  // namespace

int main(int argc, char **argv) {
  std::string endpoint = "tcp://127.0.0.1:5555";
  int frames = 600;
  double noise_px = 0.5, tol_mm = 1.0, tol_deg = 0.5;
  double init[6] = {0.03, -0.02, 0.30, 0.25, -0.2, 0.35};  // t (m), theta-u (rad) wrt T_cdo
  double shown[6] = {0, 0, 0, 0, 0, 0};  // --teach: the shown pose, t and theta-u added to T_cdo's
  bool teach = false;
  for (int i = 1; i < argc; ++i) {
    std::string a = argv[i];
    auto next = [&]() -> const char * {
      if (i + 1 >= argc) {
        std::fprintf(stderr, "error: %s needs a value\n", a.c_str());
        std::exit(2);
      }
      return argv[++i];
    };
    if (a == "--endpoint") endpoint = next();
    else if (a == "--frames") frames = std::atoi(next());
    else if (a == "--noise-px") noise_px = std::atof(next());
    else if (a == "--tolerance-mm") tol_mm = std::atof(next());
    else if (a == "--tolerance-deg") tol_deg = std::atof(next());
    else if (a == "--initial")
      for (double &x : init) x = std::atof(next());
    else if (a == "--teach") {
      teach = true;
      for (double &x : shown) x = std::atof(next());
    }
    else {
      std::fprintf(stderr, "usage: %s [--endpoint E] [--frames N] [--noise-px S] "
                           "[--initial tx ty tz tux tuy tuz] [--tolerance-mm T] [--tolerance-deg R] "
                           "[--teach tx ty tz tux tuy tuz]\n",
                   argv[0]);
      return 2;
    }
  }

  try {
    Link link(endpoint, 60000);  // the first reply may wait for the server to finish compiling
    const json info = link.request({{"type", "ping"}});
    if (info.at("status") != "ok") throw std::runtime_error("ping: " + info.dump());
    const json &cfg = info.at("config");
    const json &K = cfg.at("K");
    const vpCameraParameters cam(K[0][0].get<double>(), K[1][1].get<double>(), K[0][2].get<double>(),
                                 K[1][2].get<double>());
    const double dt = cfg.at("dt").get<double>();
    const vpHomogeneousMatrix configured = to_visp(cfg.at("T_cdo"));
    vpHomogeneousMatrix cdMo = configured;

    std::vector<vpPoint> points;
    for (const auto &X : info.at("keypoints"))
      points.emplace_back(X[0].get<double>(), X[1].get<double>(), X[2].get<double>());

    std::mt19937 rng(0);
    std::normal_distribution<double> noise(0.0, noise_px);
    const double var = std::pow(std::max(noise_px, 0.3), 2);
    json kp, cov;

    if (teach) {  // the robot held at the shown pose while the server collects its frames
      cdMo = displaced(configured, shown, true);
      const int n = cfg.at("teach_frames").get<int>();
      json reply;
      for (int k = 0; k < n; ++k) {
        keypoints(points, cdMo, cam, rng, noise, var, kp, cov);
        reply = link.request({{"type", "teach"}, {"restart", k == 0}, {"keypoints", kp}, {"covariances", cov}});
      }
      if (reply.at("status") != "ok") throw std::runtime_error("teach: " + reply.dump());
      const vpHomogeneousMatrix taught = to_visp(reply.at("T_cdo"));
      const vpHomogeneousMatrix d = cdMo * taught.inverse();
      std::printf("taught T_cdo from %d frames: %.3f mm, %.3f deg from the shown pose\n", n,
                  d.getTranslationVector().frobeniusNorm() * 1e3,
                  vpThetaUVector(d.getRotationMatrix()).getTheta() * 180.0 / M_PI);
    }

    // Initial pose: the configured desired one with the camera displaced.
    vpHomogeneousMatrix cMo = displaced(configured, init, false);
    const vpHomogeneousMatrix wMo;  // the object at the world origin
    vpSimulatorCamera robot;
    robot.setSamplingTime(dt);
    robot.setPosition(wMo * cMo.inverse());

    if (link.request({{"type", "reset"}}).at("status") != "ok") throw std::runtime_error("reset failed");

    int still = 0, seq = 0, not_ok = 0;
    vpColVector v(6);
    for (; seq < frames; ++seq) {
      robot.getPosition(cMo);  // wMc
      cMo = cMo.inverse() * wMo;
      keypoints(points, cMo, cam, rng, noise, var, kp, cov);
      const json reply = link.request({{"type", "frame"},
                                       {"seq", seq},
                                       {"stamp", now_seconds()},
                                       {"dt", dt},
                                       {"keypoints", kp},
                                       {"covariances", cov}});
      const std::string status = reply.at("status");
      for (unsigned i = 0; i < 6; ++i) v[i] = status == "ok" ? reply.at("velocity")[i].get<double>() : 0.0;
      if (status != "ok") {
        ++not_ok;
        std::fprintf(stderr, "frame %d: %s: %s\n", seq, status.c_str(), reply.at("error").dump().c_str());
      }
      robot.setVelocity(vpRobot::CAMERA_FRAME, v);
      const double lin = std::sqrt(v[0] * v[0] + v[1] * v[1] + v[2] * v[2]);
      const double ang = std::sqrt(v[3] * v[3] + v[4] * v[4] + v[5] * v[5]);
      still = (status == "ok" && lin < 5e-4 && ang < 2e-3) ? still + 1 : 0;
      if (still >= 10) break;
    }
    robot.setVelocity(vpRobot::CAMERA_FRAME, vpColVector(6, 0.0));
    robot.getPosition(cMo);
    cMo = cMo.inverse() * wMo;
    const vpHomogeneousMatrix cdMc = cdMo * cMo.inverse();
    const double te = cdMc.getTranslationVector().frobeniusNorm() * 1e3;
    const vpThetaUVector tu(cdMc.getRotationMatrix());
    const double re = std::sqrt(tu[0] * tu[0] + tu[1] * tu[1] + tu[2] * tu[2]) * 180.0 / M_PI;
    std::printf("frames: %d (%s), replies not ok: %d\n", seq + (seq < frames), still >= 10 ? "converged" : "frame cap", not_ok);
    std::printf("final pose error%s: translation %.3f mm, rotation %.3f deg\n",
                teach ? " (against the shown pose)" : "", te, re);
    return (te <= tol_mm && re <= tol_deg) ? 0 : 1;
  } catch (const std::exception &e) {
    std::fprintf(stderr, "error: %s\n", e.what());
    return 2;
  }
}
