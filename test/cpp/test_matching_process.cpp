// Stereo matching in a child process (softtrack_stereo_matcher): same disparity as in-process
// matching, the child in a session and scheduling class of its own, and a child that dies, hangs
// or is missing costs a pair, never the caller.
#include <algorithm>
#include <chrono>
#include <sys/wait.h>
#include <utility>
#include <cerrno>
#include <climits>
#include <cstdlib>
#include <cstdio>
#include <fstream>
#include <string>
#include <thread>

#include <gtest/gtest.h>
#include <opencv2/core.hpp>
#include <opencv2/imgproc.hpp>
#include <sched.h>
#include <signal.h>
#include <sys/resource.h>
#include <sys/socket.h>
#include <sys/stat.h>
#include <unistd.h>

#include "softtrack/matching_process.h"

using softtrack::DisparityMatcher;
using softtrack::MatcherSettings;
using softtrack::MatchingProcess;

namespace
{
/// A textured pair whose right image is the left one shifted by `shift` pixels.
void texturedPair(cv::Mat& left, cv::Mat& right, int shift = 8, cv::Size size = cv::Size(320, 240))
{
  cv::Mat noise(size.height, size.width + shift, CV_8UC1);
  cv::RNG rng(7);
  rng.fill(noise, cv::RNG::UNIFORM, 0, 255);
  cv::GaussianBlur(noise, noise, cv::Size(3, 3), 0.8);
  left = noise(cv::Rect(0, 0, size.width, size.height)).clone();  // left x is right x - shift
  right = noise(cv::Rect(shift, 0, size.width, size.height)).clone();
}

MatcherSettings twoStripes(int disparities = 32)
{
  MatcherSettings s;
  s.num_disparities = disparities;
  s.threads = 2;
  return s;
}

int differingPixels(const cv::Mat& a, const cv::Mat& b)
{
  if (a.size() != b.size() || a.type() != b.type())
    return -1;
  cv::Mat diff;
  cv::compare(a, b, diff, cv::CMP_NE);
  return cv::countNonZero(diff);
}

bool alive(pid_t pid)
{
  return pid > 0 && kill(pid, 0) == 0;
}

/// A child started by matching one textured pair.
class StartedChild : public testing::Test
{
protected:
  void SetUp() override
  {
    texturedPair(left, right);
    ASSERT_EQ(process.compute(twoStripes(), left, right, disparity), "");
  }
  cv::Mat left, right, disparity;
  MatchingProcess process{ SOFTTRACK_MATCHER };
};
}  // namespace

TEST(MatchingProcess, SameDisparityAsInProcessForEachSettings)
{
  cv::Mat left, right;
  texturedPair(left, right);
  MatchingProcess process(SOFTTRACK_MATCHER);
  for (int disparities : { 32, 16, 48 })  // a change of settings rebuilds the child's matcher
  {
    cv::Mat expected, got;
    DisparityMatcher(twoStripes(disparities)).compute(left, right, expected);
    ASSERT_EQ(process.compute(twoStripes(disparities), left, right, got), "");
    EXPECT_EQ(differingPixels(expected, got), 0) << disparities << " disparities";
  }
  // the pair is matched, not copied: most pixels find the 8-pixel shift
  cv::Mat got;
  ASSERT_EQ(process.compute(twoStripes(), left, right, got), "");
  cv::Mat right_shift;
  cv::compare(got, 8 * 16, right_shift, cv::CMP_EQ);
  EXPECT_GT(cv::countNonZero(right_shift), got.total() / 2);
  EXPECT_EQ(process.starts(), 1u);
}

TEST(MatchingProcess, NiceIsClampedToWhatAProcessMayGiveItself)
{
  EXPECT_EQ(softtrack::clampNice(-3), 0);
  EXPECT_EQ(softtrack::clampNice(0), 0);
  EXPECT_EQ(softtrack::clampNice(10), 10);
  EXPECT_EQ(softtrack::clampNice(19), 19);
  EXPECT_EQ(softtrack::clampNice(25), 19);
}

TEST(MatchingProcess, AGroupNiceOutOfRangeIsClampedByTheChild)
{
  cv::Mat left, right, disparity;
  texturedPair(left, right);
  MatchingProcess process(SOFTTRACK_MATCHER, 40);
  ASSERT_EQ(process.compute(twoStripes(), left, right, disparity), "");
  errno = 0;
  EXPECT_EQ(getpriority(PRIO_PROCESS, static_cast<id_t>(process.pid())), 19);
}

TEST(MatchingProcess, LeadsItsOwnSessionAtTheGroupNiceItWasGiven)
{
  cv::Mat left, right, disparity;
  texturedPair(left, right);
  MatchingProcess process(SOFTTRACK_MATCHER, 13);
  ASSERT_EQ(process.compute(twoStripes(), left, right, disparity), "");
  const pid_t pid = process.pid();
  ASSERT_GT(pid, 0);
  EXPECT_EQ(getsid(pid), pid) << "the matcher must lead a session (an autogroup) of its own";
  EXPECT_NE(getsid(pid), getsid(0));
  EXPECT_EQ(sched_getscheduler(pid), SCHED_IDLE);
  std::ifstream autogroup("/proc/" + std::to_string(pid) + "/autogroup");
  if (autogroup)  // only where the kernel has autogroups
  {
    std::string line;
    std::getline(autogroup, line);
    EXPECT_NE(line.find("nice 13"), std::string::npos) << line;
  }
  errno = 0;
  EXPECT_EQ(getpriority(PRIO_PROCESS, static_cast<id_t>(pid)), 13);
}

TEST_F(StartedChild, RunsAtTheDefaultGroupNice)
{
  std::ifstream autogroup("/proc/" + std::to_string(process.pid()) + "/autogroup");
  if (autogroup)
  {
    std::string line;
    std::getline(autogroup, line);
    EXPECT_NE(line.find("nice " + std::to_string(MatchingProcess::kDefaultGroupNice)), std::string::npos) << line;
  }
  errno = 0;
  EXPECT_EQ(getpriority(PRIO_PROCESS, static_cast<id_t>(process.pid())), MatchingProcess::kDefaultGroupNice);
}

TEST_F(StartedChild, KilledCostsOnePairAndIsRestarted)
{
  const pid_t first = process.pid();
  ASSERT_EQ(kill(first, SIGKILL), 0);
  std::this_thread::sleep_for(std::chrono::milliseconds(100));
  const std::string error = process.compute(twoStripes(), left, right, disparity);
  EXPECT_NE(error, "") << "a dead child cannot have matched the pair";
  EXPECT_EQ(process.pid(), 0);
  ASSERT_EQ(process.compute(twoStripes(), left, right, disparity), "");
  EXPECT_NE(process.pid(), first);
  EXPECT_EQ(process.starts(), 2u);
}

TEST(MatchingProcess, BadPairIsRefusedWithoutStartingOrKillingTheChild)
{
  cv::Mat left, right, disparity;
  texturedPair(left, right);
  MatchingProcess process(SOFTTRACK_MATCHER);
  EXPECT_NE(process.compute(twoStripes(), left, right(cv::Rect(0, 0, 100, 100)), disparity), "");
  EXPECT_EQ(process.starts(), 0u);
  ASSERT_EQ(process.compute(twoStripes(), left, right, disparity), "");
  cv::Mat color;
  cv::cvtColor(left, color, cv::COLOR_GRAY2BGR);
  EXPECT_NE(process.compute(twoStripes(), color, right, disparity), "");
  EXPECT_TRUE(alive(process.pid()));
  // OpenCV itself refusing the settings (a block larger than the image) is answered by the child,
  // which stays up for the next pair
  MatcherSettings huge = twoStripes();
  huge.block_size = 301;
  huge.algorithm = MatcherSettings::BM;
  cv::Mat tiny_left = left(cv::Rect(0, 0, 40, 40)).clone(), tiny_right = right(cv::Rect(0, 0, 40, 40)).clone();
  const std::string refused = process.compute(huge, tiny_left, tiny_right, disparity);
  EXPECT_NE(refused.find("SADWindowSize"), std::string::npos) << refused;
  const pid_t pid = process.pid();
  EXPECT_EQ(process.compute(twoStripes(), left, right, disparity), "");
  EXPECT_EQ(process.pid(), pid) << "an error answer must not cost the child";
}

TEST(MatchingProcess, MissingOrHangingChildIsAnErrorNotAHang)
{
  cv::Mat left, right, disparity;
  texturedPair(left, right);
  MatchingProcess missing("/nonexistent/softtrack_stereo_matcher");
  const std::string error = missing.compute(twoStripes(), left, right, disparity);
  EXPECT_NE(error.find("could not start"), std::string::npos) << error;

  char path[] = "/tmp/softtrack_hanging_matcherXXXXXX";
  const int fd = mkstemp(path);
  ASSERT_GE(fd, 0);
  const std::string script = "#!/bin/sh\nexec sleep 30\n";
  ASSERT_EQ(write(fd, script.data(), script.size()), static_cast<ssize_t>(script.size()));
  close(fd);
  chmod(path, 0755);
  MatchingProcess hanging(path, MatchingProcess::kDefaultGroupNice, 0.5);
  const auto t0 = std::chrono::steady_clock::now();
  const std::string timeout = hanging.compute(twoStripes(), left, right, disparity);
  const double seconds = std::chrono::duration<double>(std::chrono::steady_clock::now() - t0).count();
  unlink(path);
  EXPECT_NE(timeout, "");
  EXPECT_LT(seconds, 5.0);
  EXPECT_EQ(hanging.pid(), 0) << "the hanging child is stopped";
}

TEST(ServeMatching, GarbageAndClosedStreamsEndTheLoopWithoutCrashing)
{
  int fds[2];
  ASSERT_EQ(socketpair(AF_UNIX, SOCK_STREAM, 0, fds), 0);
  std::string garbage(256, '\xab');
  ASSERT_EQ(write(fds[0], garbage.data(), garbage.size()), static_cast<ssize_t>(garbage.size()));
  EXPECT_EQ(softtrack::serveMatching(fds[1]), 1);
  char answer[64];
  EXPECT_GT(read(fds[0], answer, sizeof answer), 0) << "the server says why before it stops";
  close(fds[0]);
  close(fds[1]);

  ASSERT_EQ(socketpair(AF_UNIX, SOCK_STREAM, 0, fds), 0);
  close(fds[0]);
  EXPECT_EQ(softtrack::serveMatching(fds[1]), 0) << "a closed stream is the normal end";
  close(fds[1]);
}

/// Exit code and output (stdout and stderr) of a shell command.
std::pair<int, std::string> run(const std::string& command)
{
  std::string output;
  FILE* pipe = popen((command + " 2>&1").c_str(), "r");
  char buffer[512];
  while (pipe && fgets(buffer, sizeof buffer, pipe))
    output += buffer;
  const int status = pipe ? pclose(pipe) : -1;
  return { WIFEXITED(status) ? WEXITSTATUS(status) : -1, output };
}

TEST(StereoMatcherExecutable, StartedByHandSaysSoInOneLine)
{
  for (const std::string args : { "", " --fd 3", " --fd 3 --parent 1" })
  {
    const auto result = run(std::string(SOFTTRACK_MATCHER) + args);
    EXPECT_NE(result.first, 0) << args;
    EXPECT_EQ(std::count(result.second.begin(), result.second.end(), '\n'), 1) << args << ": " << result.second;
    EXPECT_EQ(result.second.rfind("softtrack_stereo_matcher: ", 0), 0u) << result.second;
  }
}

TEST(MatchingProcess, DefaultExecutableIsBesideTheLibrary)
{
  // the nodelet finds the executable without a parameter, in the devel space as installed
  const std::string path = softtrack::defaultMatcherExecutable();
  char found[4096], built[4096];
  ASSERT_NE(realpath(path.c_str(), found), nullptr) << path;
  ASSERT_NE(realpath(SOFTTRACK_MATCHER, built), nullptr);
  EXPECT_EQ(std::string(found), std::string(built));
}

int main(int argc, char** argv)
{
  testing::InitGoogleTest(&argc, argv);
  return RUN_ALL_TESTS();
}
